"""The online predictor's per-frame path stays on its device."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from device_testing import DeviceAudit

from model.aggregation.decoder import AggregationDecoder
from model.online.predictor import OnlinePredictor
from model.qcnet.network import QCNet
from model.variant import Variant
from pipeline.online.scenes import synthetic_drive, synthetic_map


def _stream(base: QCNet, aggregator: AggregationDecoder, variant: Variant, encoding: str,
            agents: int) -> list[int]:
    """Stream a drive; assert no factory off the device -> host copies per predicted frame."""
    rng = np.random.default_rng(3)
    predictor = OnlinePredictor(base, aggregator, variant.num_frames, encoding, device="cpu")
    predictor.set_map(synthetic_map(rng, 12))
    frames = list(synthetic_drive(rng, agents, variant.num_historical_steps + 2,
                                  lifetime=(5, 20), drop=0.1))
    for frame in frames[:-4]:
        predictor.observe(frame)
    copies = []
    for frame in frames[-4:]:
        with DeviceAudit("cpu") as audit:
            pred = predictor.step(frame)
        assert audit.factories == [], audit.factories[:3]
        assert pred.traj.device.type == "cpu"
        copies.append(len(audit.host_copies))
    return copies


@pytest.mark.parametrize("encoding", ["incremental", "full"])
def test_frames_make_no_tensor_off_device(base: QCNet, aggregator: AggregationDecoder,
                                          variant: Variant, encoding: str) -> None:
    few = _stream(base, aggregator, variant, encoding, 3)
    many = _stream(base, aggregator, variant, encoding, 30)
    # Host copies (GPU syncs) are per frame, never per track.
    assert max(many) <= max(few), (few, many)


def test_device_argument_moves_the_models(base: QCNet, aggregator: AggregationDecoder,
                                          variant: Variant) -> None:
    predictor = OnlinePredictor(base, aggregator, variant.num_frames, device="cpu")
    assert predictor.device == torch.device("cpu")
    assert predictor.pos.device == torch.device("cpu")
    assert next(aggregator.parameters()).device == torch.device("cpu")

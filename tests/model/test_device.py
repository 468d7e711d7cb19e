"""Every tensor of a forward is made on its input's device (``device_testing.DeviceAudit``)."""

from __future__ import annotations

import numpy as np
import torch
from device_testing import DeviceAudit, unexpected_host_copies
from qcnet_testing import synthetic_scene

from model.aggregation.checkpoint import init_from_base
from model.aggregation.decoder import AggregationDecoder
from model.online.incremental import map_batch
from model.qcnet.batch import collate
from model.qcnet.config import QCNetConfig
from model.qcnet.losses import qcnet_loss
from model.qcnet.modules.decoder import DecoderInputs
from model.qcnet.network import QCNet
from model.variant import V50_60
from pipeline.online.scenes import synthetic_map


def _model_and_batch() -> tuple[QCNet, dict]:
    torch.manual_seed(0)
    model = QCNet(QCNetConfig.for_variant(V50_60, "small"))
    scene = synthetic_scene(np.random.default_rng(0), 8, 6, 110, 50)
    return model, collate([scene])


def test_audit_catches_a_factory_without_device() -> None:
    # map_batch builds its tensors on the host on purpose (input preparation): the audit
    # must see them, or an empty finding below would prove nothing.
    with DeviceAudit("cpu:0") as audit:
        map_batch(synthetic_map(np.random.default_rng(0), 4))
    assert any("incremental.py" in f and "torch.zeros" in f for f in audit.factories)


def test_base_forward_and_training_step_make_no_tensor_off_device() -> None:
    model, batch = _model_and_batch()
    model.eval()
    with torch.no_grad(), DeviceAudit("cpu") as audit:
        model(batch)
    assert audit.factories == [] and unexpected_host_copies(audit) == []
    model.train()
    with DeviceAudit("cpu") as audit:
        qcnet_loss(model(batch), batch, model.config)["total"].backward()
    assert audit.factories == [] and unexpected_host_copies(audit) == []


def test_aggregation_decoder_makes_no_tensor_off_device() -> None:
    model, batch = _model_and_batch()
    model.eval()
    with torch.no_grad():
        inputs = DecoderInputs.from_scene(batch, model.encoder(batch), model.config)
    cfg = model.config
    for agg in ("add", "mean", "cross_attn"):
        decoder = AggregationDecoder(cfg, agg, V50_60.horizon_slice(V50_60.latest_step)).eval()
        init_from_base(decoder, model.decoder.state_dict())
        a = inputs.x_hist.shape[0]
        queries = torch.randn(a, V50_60.num_frames, cfg.num_modes, cfg.hidden_dim)
        mask = torch.rand(a, V50_60.num_frames) > 0.3
        with torch.no_grad(), DeviceAudit("cpu") as audit:
            decoder.aggregate_decode(inputs, queries, mask)
        assert audit.factories == [] and unexpected_host_copies(audit) == [], agg

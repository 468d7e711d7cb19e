"""The online predictor against full recomputation and the offline cache-plus-decoder path."""

from __future__ import annotations

import numpy as np
import torch

from model.aggregation.decoder import AggregationDecoder
from model.metrics import to_agent_frame
from model.online.predictor import OnlinePredictor, Prediction
from model.qcnet.network import QCNet
from model.variant import Variant
from pipeline.aggregation.frames import assemble, frame_batches
from pipeline.online.scenes import record_frames
from pipeline.shards.scenario import ScenarioRecord


def _local(pred: Prediction, origin: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """World trajectories [B, K, S, 2] (float64) -> each track's frame, float32."""
    b, k, s, _ = pred.traj.shape
    return to_agent_frame(pred.traj.reshape(b, k * s, 2), origin.double(),
                          heading.double()).view(b, k, s, 2).float()


def test_incremental_equals_full_recomputation(
        base: QCNet, aggregator: AggregationDecoder, record: ScenarioRecord) -> None:
    """The small config's receptive field (1 layer x span 10 + 20 decoder steps) lies inside
    the 50-step window, so the window's first-step rule never reaches the decoder."""
    cfg = base.config
    assert cfg.num_agent_layers * cfg.span < cfg.num_historical_steps - cfg.t2m_steps
    online = {e: OnlinePredictor(base, aggregator, encoding=e) for e in ("incremental", "full")}
    for p in online.values():
        p.set_map(record.map_features)
    for frame in record_frames(record, last=cfg.num_historical_steps + 2):
        inc, full = (p.step(frame) for p in online.values())
        if frame.step < cfg.num_historical_steps - 1:
            continue
        origin = torch.from_numpy(frame.position)
        heading = torch.from_numpy(frame.heading)
        assert inc.track_id == full.track_id
        assert torch.allclose(_local(inc, origin, heading), _local(full, origin, heading),
                              atol=1e-4)
        assert torch.allclose(inc.prob, full.prob, atol=1e-5)


def test_replay_equals_offline_path(base: QCNet, aggregator: AggregationDecoder,
                                    record: ScenarioRecord, variant: Variant) -> None:
    """Frame-by-frame replay == per-frame windows + base + cache batch + aggregation decoder.

    Online, a track is predicted where it is observed at the current step (no future is
    known): the offline frames get that predict mask too.
    """
    t = variant.num_historical_steps
    frames = frame_batches([record], variant)
    row_of = {str(tid): i for i, tid in enumerate(record.track_id)}
    for batch, step in zip(frames, variant.frame_steps, strict=True):
        rows = [row_of[a] for a in batch["agent__id"]]
        seen = torch.from_numpy(record.observed[rows, step].astype(bool))
        batch["agent__predict_mask"][:, t:] = seen[:, None]
    cache = assemble(base, frames, variant, [record.scenario_id], categories=None)
    offline = aggregator(cache)

    online = OnlinePredictor(base, aggregator, num_frames=variant.num_frames)
    online.set_map(record.map_features)
    pred = None
    for frame in record_frames(record, last=variant.latest_step):
        pred = online.step(frame, cache.track_id if frame.step == variant.latest_step else [])
    assert pred is not None and pred.track_id == cache.track_id
    origin, heading = cache.inputs.pos_hist[:, -1], cache.inputs.head_hist[:, -1]
    assert torch.equal(pred.num_frames, cache.frame_mask.sum(dim=1))
    assert torch.allclose(_local(pred, origin, heading), offline["loc_refine"], atol=1e-4)
    assert torch.allclose(pred.prob, torch.softmax(offline["pi"], dim=-1), atol=1e-5)
    # The ensemble does change the prediction: the test compares more than the base.
    assert not torch.allclose(pred.traj, pred.single_traj[:, :, : pred.traj.shape[2]], atol=1e-2)


def test_map_change_rebuilds_caches(base: QCNet, record: ScenarioRecord) -> None:
    """Setting the map mid-drive rebuilds the incremental caches from the raw history: the
    result matches a predictor that had that map from the start, inside the receptive field."""
    t = base.config.num_historical_steps
    changed = {**record.map_features,
               "map_polygon__orientation": record.map_features["map_polygon__orientation"] + 0.1}
    late, early = OnlinePredictor(base, None), OnlinePredictor(base, None)
    late.set_map(record.map_features)
    early.set_map(changed)
    for frame in record_frames(record, last=2 * t):
        if frame.step == t:
            late.set_map(changed)
        a, b = late.step(frame), early.step(frame)
    origin, heading = torch.from_numpy(frame.position), torch.from_numpy(frame.heading)
    assert torch.allclose(_local(a, origin, heading), _local(b, origin, heading), atol=1e-4)
    assert np.isfinite(a.traj.numpy()).all()

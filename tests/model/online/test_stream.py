"""Bounded memory over a long drive, and the predictor's answers to bad frames."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from model.online.predictor import Frame, FrameError, OnlinePredictor
from model.qcnet.network import QCNet
from pipeline.online.scenes import synthetic_drive, synthetic_map


@pytest.fixture
def online(base: QCNet) -> OnlinePredictor:
    predictor = OnlinePredictor(base, None, capacity=4)
    predictor.set_map(synthetic_map(np.random.default_rng(0), 20, extent=40.0))
    return predictor


def _frames(count: int, seed: int = 1, **kwargs: object) -> list[Frame]:
    return list(synthetic_drive(np.random.default_rng(seed), 6, count, extent=40.0, **kwargs))


def test_long_drive_evicts_and_stays_bounded(online: OnlinePredictor) -> None:
    """500 frames of tracks living 5-40 steps: every vanished track is evicted after T
    steps, slots are reused, and the buffers stop growing."""
    window = online.window
    seen: dict[str, int] = {}
    capacities = []
    for frame in _frames(500, lifetime=(5, 40), drop=0.1):
        pred = online.step(frame)
        assert pred.track_id == list(frame.track_id)
        assert torch.isfinite(pred.traj).all()
        seen.update(dict.fromkeys(frame.track_id, frame.step))
        live = {t for t, last in seen.items() if frame.step - last < window}
        assert set(online.slot_of) == live
        capacities.append(online.capacity)
    assert len(seen) > 60  # many tracks came and went
    assert online.capacity < len(seen) and capacities[-1] == capacities[len(capacities) // 2]


def test_skipped_step_is_a_missing_observation(base: QCNet, online: OnlinePredictor) -> None:
    other = OnlinePredictor(base, None)
    other.set_map(_MAP)
    online.set_map(_MAP)
    frames = _frames(30)
    for frame in frames:
        if frame.step == 20:  # skipped here, an empty frame there
            empty = Frame(20, [], np.zeros(0, np.int64), np.zeros((0, 2), np.float32),
                          np.zeros(0, np.float32), np.zeros((0, 2), np.float32))
            other.step(empty)
            continue
        a, b = online.step(frame), other.step(frame)
    assert torch.allclose(a.traj, b.traj, atol=1e-6)


_MAP = synthetic_map(np.random.default_rng(3), 20, extent=40.0)


def test_bad_frames_raise(online: OnlinePredictor) -> None:
    frames = _frames(3)
    online.step(frames[0])
    good = frames[1]
    dup = dataclasses.replace(good, track_id=[good.track_id[0]] * len(good.track_id))
    with pytest.raises(FrameError, match="duplicate track id"):
        online.step(dup)
    pos = good.position.copy()
    pos[1, 0] = np.nan
    with pytest.raises(FrameError, match="non-finite position"):
        online.step(dataclasses.replace(good, position=pos))
    vel = good.velocity.copy()
    vel[0, 1] = np.inf
    with pytest.raises(FrameError, match="non-finite velocity"):
        online.step(dataclasses.replace(good, velocity=vel))
    with pytest.raises(FrameError, match="shape"):
        online.step(dataclasses.replace(good, heading=good.heading[:-1]))
    with pytest.raises(FrameError, match="agent types"):
        online.step(dataclasses.replace(good, agent_type=good.agent_type + 20))
    with pytest.raises(FrameError, match="not in the frame"):
        online.step(good, tracks=["no-such-track"])
    # A refused frame changes nothing: the same step is accepted afterwards...
    online.step(frames[1])
    # ...but neither it again nor an earlier one.
    for step in (1, 0):
        with pytest.raises(FrameError, match="timestamps must increase"):
            online.step(dataclasses.replace(frames[2], step=step))


def test_no_map_raises(base: QCNet) -> None:
    with pytest.raises(FrameError, match="no map"):
        OnlinePredictor(base, None).step(_frames(1)[0])

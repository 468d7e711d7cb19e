"""mmTransformer scenes from shard windows (``model.mmtrans.scene``)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from av1_testing import AGENT_ID, LATE_ID, OTHER_ID, write_city_map, write_sequence

from model.errors import InputError
from model.mmtrans import scene as mmscene
from model.mmtrans.config import MMTransConfig
from model.mmtrans.mmtransformer import MMTransformer
from model.mmtrans.scene import SceneRules, build_scenes, resample
from model.qcnet.batch import collate
from model.variant import VAV1
from pipeline.av1.reader import read_city_map, read_sequence
from pipeline.shards.av1_record import to_record
from pipeline.shards.vocab import VOCABS
from pipeline.shards.windows import cut_window

CONFIG = MMTransConfig()


@pytest.fixture()
def record(tmp_path):
    sequence = read_sequence(write_sequence(tmp_path / "1.csv"))
    return to_record(sequence, read_city_map(write_city_map(tmp_path / "maps"), "PIT"))


def windows(record, steps=VAV1.frame_steps):
    return collate([cut_window(record, VAV1.num_historical_steps, VAV1.num_future_steps, c)
                    for c in steps])


def focal_rows(batch, record):
    return torch.tensor([i for i, tid in enumerate(batch["agent__id"]) if tid == AGENT_ID])


def test_the_vocabulary_codes_are_the_shards(record):
    assert VOCABS["polygon_type"].index("PEDESTRIAN") == mmscene._PEDESTRIAN_POLYGON
    assert VOCABS["polygon_is_intersection"].index("True") == mmscene._INTERSECTION
    assert VOCABS["point_side"].index("CENTER") == mmscene._CENTER_SIDE
    turns = VOCABS["lane_turn_direction"]
    assert (turns.index("LEFT"), turns.index("RIGHT")) == (mmscene._TURN_LEFT, mmscene._TURN_RIGHT)
    assert VOCABS["lane_traffic_control"].index("True") == mmscene._CONTROLLED


def test_scenes_are_in_each_targets_frame(record):
    batch = windows(record)
    targets = focal_rows(batch, record)
    scenes = build_scenes(batch, CONFIG, targets)
    assert scenes.history.shape[:3] == (5, 3, 19) and scenes.lanes.shape[1:] == (4, 10, 5)
    # The AGENT moves at (1.5, -0.25) m a step, along its heading: +x in its frame.
    np.testing.assert_allclose(scenes.history[:, 0, :, 0], math.hypot(1.5, 0.25), rtol=1e-4)
    np.testing.assert_allclose(scenes.history[:, 0, :, 1], 0.0, atol=1e-4)
    np.testing.assert_allclose(scenes.position[:, 0], 0.0, atol=1e-4)
    np.testing.assert_allclose(scenes.history[0, 0, :, 2], 0.05 + 0.1 * np.arange(19), atol=1e-6)
    assert scenes.history[:, 0, :, 3].eq(1).all()
    # Its future continues along +x; to_world gives the city positions back.
    np.testing.assert_allclose(scenes.future[0, :, 1], 0.0, atol=1e-3)
    city = batch["agent__position"][targets, 20:50, :2]
    np.testing.assert_allclose(scenes.to_world(scenes.future), city, atol=1e-3)
    assert scenes.future_mask[0].all() and not scenes.future_mask[4, 26:].any()


def test_neighbours_are_kept_by_radius_and_history(record):
    batch = windows(record, (19,))
    rows = {tid: i for i, tid in enumerate(batch["agent__id"])}
    scenes = build_scenes(batch, CONFIG, torch.tensor([rows[AGENT_ID]]))
    # The AGENT, OTHERS and the AV; the late track (seen at steps 10..29) is too far.
    assert int(scenes.agent_mask.sum()) == 3
    late = batch["agent__position"][rows[LATE_ID], 19, :2]
    agent = batch["agent__position"][rows[AGENT_ID], 19, :2]
    assert torch.linalg.vector_norm(late - agent) > SceneRules().object_radius
    tight = build_scenes(batch, CONFIG, torch.tensor([rows[AGENT_ID]]),
                         SceneRules(object_radius=5.0))
    assert int(tight.agent_mask.sum()) == 1
    other = build_scenes(batch, CONFIG, torch.tensor([rows[OTHER_ID]]))
    assert int(other.agent_mask.sum()) == 3


def test_lanes_carry_the_public_attribute_codes(record):
    batch = windows(record, (19,))
    scenes = build_scenes(batch, CONFIG, focal_rows(batch, record)[:1])
    codes = scenes.lanes[0, :, 0, 2:].tolist()
    # intersection, turn direction, traffic control (lane_specs: the third lane turns right)
    assert codes == [[1, 1, 1], [2, 1, 2], [2, 3, 2], [1, 1, 1]]
    assert scenes.lane_mask.all()


def test_resample_keeps_the_ends_and_spacing():
    line = torch.tensor([[0.0, 0.0], [3.0, 0.0], [3.0, 6.0]])
    points = resample(line, 10)
    assert points.shape == (10, 2)
    np.testing.assert_allclose(points[[0, -1]], line[[0, -1]])
    # 9 m of polyline in 9 equal arcs: chords of 1 m, shorter only across the corner.
    gaps = torch.linalg.vector_norm(points[1:] - points[:-1], dim=-1)
    assert (gaps <= 1.0 + 1e-5).all() and (gaps > 0.7).all()
    on_first = points[:, 1].abs() < 1e-6
    on_second = (points[:, 0] - 3.0).abs() < 1e-6
    assert (on_first | on_second).all()
    assert resample(line[:1].expand(4, 2), 10).shape == (10, 2)


def test_the_model_runs_on_the_scenes(record):
    torch.manual_seed(0)
    batch = windows(record)
    scenes = build_scenes(batch, CONFIG, focal_rows(batch, record))
    out = MMTransformer(CONFIG)(scenes.history, scenes.position, scenes.lanes,
                                scenes.agent_mask, scenes.lane_mask)
    assert out.trajectories.shape == (5, 3, 6, 30, 2)
    assert torch.isfinite(out.trajectories).all()


def test_a_target_not_seen_at_its_current_step_is_refused(record):
    batch = windows(record, (19,))
    rows = [i for i, tid in enumerate(batch["agent__id"]) if tid == LATE_ID]
    batch["agent__valid_mask"][rows, 19] = False
    with pytest.raises(InputError, match="observed at its current step"):
        build_scenes(batch, CONFIG, torch.tensor(rows))

"""The split by intent change (``pipeline.study.intent``): moments within the frames."""

from __future__ import annotations

import json

import pytest

from model.errors import InputError
from model.variant import V50_60
from pipeline.study.intent import behaviour_index, change_moments, intent_flags

FIRST, LAST = V50_60.frame_steps[0], V50_60.latest_step  # 50, 59


def world(tmp_path, behaviour: dict[str, dict]):
    for sid, tracks in behaviour.items():
        folder = tmp_path / "val" / sid
        folder.mkdir(parents=True)
        (folder / f"behaviour_{sid}.json").write_text(json.dumps(tracks))
    return tmp_path


def test_moments_are_the_changes_of_mind():
    assert change_moments("stop", [40, 70]) == [40, 70]
    assert change_moments("abort", [40, 60]) == [40, 50]
    assert change_moments("late_decision", [55]) == [55]


def test_an_agent_changed_when_a_moment_lies_between_the_frames(tmp_path):
    root = world(tmp_path, {"s1": {"1": {"stop": [FIRST + 2, FIRST + 30]},
                                   "2": {"stop": [FIRST - 30, FIRST - 5]},
                                   "3": {"late_decision": [LAST]},
                                   "4": {"abort": [FIRST - 20, FIRST + 22]}},
                            "s2": {}})
    flags = intent_flags(["s1", "s1", "s1", "s1", "s1", "s2", "s3"],
                         ["1", "2", "3", "4", "5", "1", "1"], behaviour_index(root),
                         V50_60)
    assert flags["changed"].tolist() == [True, False, True, True, False, False, False]
    assert flags["stop"].tolist() == [True, True, False, False, False, False, False]
    assert flags["stop_in_frames"].tolist() == [True, False, False, False, False, False, False]
    assert flags["abort_in_frames"][3]  # it turned back at step 51


def test_a_world_without_behaviour_files_is_refused(tmp_path):
    (tmp_path / "val" / "s1").mkdir(parents=True)
    with pytest.raises(InputError, match="no behaviour_<id>.json"):
        behaviour_index(tmp_path)


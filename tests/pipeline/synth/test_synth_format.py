"""The synthetic world is in AV2's exact file format and loads with av2's own loaders."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from av2.datasets.motion_forecasting.data_schema import ObjectType, TrackCategory
from av2.datasets.motion_forecasting.scenario_serialization import (
    load_argoverse_scenario_parquet,
)
from av2.map.map_api import ArgoverseStaticMap

from model.variant import BENCHMARK_OBSERVED, TOTAL_STEPS

#: The av2-api repository's own fixture: the one file written by AV2's tooling unchanged.
AUTHENTIC = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


def _authentic(fixture_dirs, scenario_files):
    return scenario_files(next(d for d in fixture_dirs if d.name == AUTHENTIC))


def test_parquet_schema_equals_the_real_one(synth_dirs, fixture_dirs, scenario_files):
    reference = pq.read_schema(_authentic(fixture_dirs, scenario_files)[0])
    for folder in synth_dirs:
        schema = pq.read_schema(scenario_files(folder)[0])
        assert schema.names == reference.names
        assert [str(t) for t in schema.types] == [str(t) for t in reference.types]
        assert set(schema.metadata) == set(reference.metadata)  # the pandas block
    # The converted fixtures drop two optional columns and widen strings; every one of their
    # columns still exists with the same kind of type.
    for folder in fixture_dirs:
        other = pq.read_schema(scenario_files(folder)[0])
        for name in other.names:
            assert name in reference.names


def test_column_values_follow_av2(synth_dirs, scenario_files):
    types = {t.value for t in ObjectType}
    categories = {c.value for c in TrackCategory}
    for folder in synth_dirs:
        table = pq.read_table(scenario_files(folder)[0]).to_pydict()
        assert set(table["object_type"]) <= types
        assert set(table["object_category"]) <= categories
        assert set(table["scenario_id"]) == {folder.name}
        assert set(table["num_timestamps"]) == {TOTAL_STEPS}
        start, end = table["start_timestamp"][0], table["end_timestamp"][0]
        assert end - start == pytest.approx((TOTAL_STEPS - 1) * 1e8)
        steps = np.array(table["timestep"])
        assert np.array_equal(np.array(table["observed"]), steps < BENCHMARK_OBSERVED)
        track = np.array(table["track_id"])
        # One contiguous block per track, sorted by id with the AV last, steps increasing.
        starts = np.r_[True, track[1:] != track[:-1]]
        blocks = track[starts]
        assert len(blocks) == len(set(blocks)) and list(blocks) == sorted(blocks)
        assert blocks[-1] == "AV"
        same = ~starts[1:]
        assert np.all(np.diff(steps)[same] == 1)
        category = dict(zip(table["track_id"], table["object_category"], strict=True))
        focal = table["focal_track_id"][0]
        assert category[focal] == TrackCategory.FOCAL_TRACK.value
        assert [t for t, c in category.items() if c == 3] == [focal]
        assert category["AV"] == TrackCategory.UNSCORED_TRACK.value


def test_every_file_loads_with_av2(synth_dirs, scenario_files):
    for folder in synth_dirs:
        parquet, archive = scenario_files(folder)
        scenario = load_argoverse_scenario_parquet(parquet)
        static_map = ArgoverseStaticMap.from_json(archive)
        assert scenario.scenario_id == folder.name
        focal = next(t for t in scenario.tracks if t.track_id == scenario.focal_track_id)
        assert focal.category == TrackCategory.FOCAL_TRACK
        assert len(static_map.vector_lane_segments) > 10
        assert static_map.vector_drivable_areas
        lane = next(iter(static_map.vector_lane_segments))
        assert static_map.get_lane_segment_centerline(lane).shape[1] == 3


def test_map_json_has_the_real_structure(synth_dirs, fixture_dirs, scenario_files):
    real = json.loads(_authentic(fixture_dirs, scenario_files)[1].read_text())
    lane_keys = set(next(iter(real["lane_segments"].values())))
    area_keys = set(next(iter(real["drivable_areas"].values())))
    crossing_keys = set(next(iter(real["pedestrian_crossings"].values())))
    crossings = 0
    for folder in synth_dirs:
        text = scenario_files(folder)[1].read_text()
        world = json.loads(text)
        assert text == json.dumps(world, sort_keys=True)  # the real files' layout
        assert set(world) == set(real)
        for key, lane in world["lane_segments"].items():
            assert set(lane) == lane_keys and lane["id"] == int(key)
            assert set(lane["centerline"][0]) == {"x", "y", "z"}
        for key, area in world["drivable_areas"].items():
            assert set(area) == area_keys and area["id"] == int(key)
        for crossing in world["pedestrian_crossings"].values():
            assert set(crossing) == crossing_keys
            assert len(crossing["edge1"]) == len(crossing["edge2"]) == 2
        crossings += len(world["pedestrian_crossings"])
        # City-like coordinates: thousands of metres from the origin, as in AV2.
        x = next(iter(world["lane_segments"].values()))["centerline"][0]["x"]
        y = next(iter(world["lane_segments"].values()))["centerline"][0]["y"]
        assert max(abs(x), abs(y)) > 500
    assert crossings > 0


def _centerline_spacings(archive) -> np.ndarray:
    world = json.loads(archive.read_text())
    steps = []
    for lane in world["lane_segments"].values():
        c = np.array([[p["x"], p["y"]] for p in lane["centerline"]])
        steps.append(np.linalg.norm(np.diff(c, axis=0), axis=1))
    return np.concatenate(steps)


@pytest.mark.parametrize("which", ["synthetic", "real"])
def test_centerlines_are_sampled_about_every_two_metres(which, synth_dirs, fixture_dirs,
                                                        scenario_files):
    dirs = synth_dirs if which == "synthetic" else fixture_dirs
    spacing = np.concatenate([_centerline_spacings(scenario_files(d)[1]) for d in dirs])
    assert spacing.max() <= 2.01
    assert 1.6 <= np.median(spacing) <= 2.0


def test_lane_graph_has_the_av2_ingredients(synth_dirs, scenario_files):
    lane_types, marks, intersection, neighbours, links = set(), set(), 0, 0, 0
    for folder in synth_dirs:
        world = json.loads(scenario_files(folder)[1].read_text())
        for lane in world["lane_segments"].values():
            lane_types.add(lane["lane_type"])
            marks |= {lane["left_lane_mark_type"], lane["right_lane_mark_type"]}
            intersection += lane["is_intersection"]
            neighbours += lane["left_neighbor_id"] is not None
            links += len(lane["successors"]) + len(lane["predecessors"])
    assert {"VEHICLE", "BIKE"} <= lane_types
    assert {"DASHED_WHITE", "SOLID_WHITE", "NONE"} <= marks
    assert any("YELLOW" in m for m in marks)
    assert intersection > 0 and neighbours > 0 and links > 0


def test_test_split_holds_only_the_history(synth_root, scenario_files):
    folders = sorted(p for p in (synth_root / "test").iterdir() if not p.name.startswith("."))
    assert folders
    for folder in folders:
        table = pq.read_table(scenario_files(folder)[0]).to_pydict()
        assert max(table["timestep"]) == BENCHMARK_OBSERVED - 1
        assert all(table["observed"])
        assert table["focal_track_id"][0] in table["track_id"]

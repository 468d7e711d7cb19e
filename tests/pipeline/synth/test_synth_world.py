"""The synthetic world is physically plausible and its focal futures are multi-modal."""

from __future__ import annotations

import json
from collections import Counter, defaultdict

import numpy as np
import pyarrow.parquet as pq
from matplotlib.path import Path as PolygonPath

from model.variant import BENCHMARK_OBSERVED, TOTAL_STEPS
from pipeline.synth.report import classify_manoeuvre
from pipeline.synth.roads import build_network
from pipeline.synth.scenario import generate, sample_world
from pipeline.synth.traffic import PlanError, simulate

VEHICLES = ("vehicle", "bus", "motorcyclist")
DT = 0.1


def _tracks(parquet):
    table = pq.read_table(parquet).to_pydict()
    track = np.array(table["track_id"])
    columns = {k: np.array(v) for k, v in table.items()}
    for tid in dict.fromkeys(table["track_id"]):
        rows = track == tid
        yield tid, str(columns["object_type"][rows][0]), {k: v[rows] for k, v in columns.items()}


def test_motion_is_physically_plausible(synth_dirs, scenario_files):
    checked = 0
    for folder in synth_dirs:
        for _, kind, t in _tracks(scenario_files(folder)[0]):
            xy = np.stack([t["position_x"], t["position_y"]], 1)
            v = np.stack([t["velocity_x"], t["velocity_y"]], 1)
            speed = np.linalg.norm(v, axis=1)
            limit = 25.0 if kind in VEHICLES else 8.0 if kind == "cyclist" else 3.5
            assert speed.max() < limit, (folder.name, kind)
            if len(xy) < 2:
                continue
            # Positions and velocities agree (tracker noise aside).
            step_speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) / DT
            assert np.median(np.abs(step_speed - (speed[1:] + speed[:-1]) / 2)) < 0.5
            if kind not in VEHICLES:
                continue
            assert np.abs(np.diff(speed) / DT).max() < 9.0, folder.name
            moving = speed > 2.0
            heading_error = np.abs(np.angle(np.exp(1j * (np.arctan2(v[:, 1], v[:, 0])
                                                          - t["heading"]))))
            assert np.degrees(heading_error[moving]).max(initial=0.0) < 15.0, folder.name
            both = moving[1:] & moving[:-1]
            yaw_rate = np.abs(np.angle(np.exp(1j * np.diff(t["heading"])))) / DT
            assert yaw_rate[both].max(initial=0.0) < 1.5, folder.name
            checked += 1
    assert checked > 100


def test_vehicles_stay_on_the_drivable_area(synth_dirs, scenario_files):
    for folder in synth_dirs:
        parquet, archive = scenario_files(folder)
        world = json.loads(archive.read_text())
        areas = [PolygonPath(np.array([[p["x"], p["y"]] for p in a["area_boundary"]]))
                 for a in world["drivable_areas"].values()]
        for tid, kind, t in _tracks(parquet):
            if kind not in VEHICLES:
                continue
            xy = np.stack([t["position_x"], t["position_y"]], 1)
            inside = np.zeros(len(xy), dtype=bool)
            for area in areas:
                inside |= area.contains_points(xy, radius=0.05) | area.contains_points(
                    xy, radius=-0.05)
            assert inside.all(), (folder.name, tid)


def test_scenarios_mix_agents_and_categories(synth_dirs, scenario_files):
    counts, types, categories = [], Counter(), Counter()
    for folder in synth_dirs:
        table = pq.read_table(scenario_files(folder)[0]).to_pydict()
        first = dict(zip(table["track_id"], zip(table["object_type"], table["object_category"],
                                                strict=True), strict=False))
        counts.append(len(first))
        types.update(k for k, _ in first.values())
        categories.update(c for _, c in first.values())
    assert 8 <= min(counts) and max(counts) <= 80
    assert {"vehicle", "pedestrian"} <= set(types)
    assert set(categories) == {0, 1, 2, 3}  # fragments, unscored, scored, focal


def test_focal_is_fully_observed_and_moves(synth_root, scenario_files):
    for folder in sorted((synth_root / "train").iterdir()):
        table = pq.read_table(scenario_files(folder)[0]).to_pydict()
        focal = np.array(table["track_id"]) == table["focal_track_id"][0]
        assert focal.sum() == TOTAL_STEPS
        assert np.array(table["object_type"])[focal][0] == "vehicle"
        xy = np.stack([table["position_x"], table["position_y"]], 1)[focal]
        assert np.linalg.norm(xy[BENCHMARK_OBSERVED - 1] - xy[0]) > 4.0


def test_focal_decisions_match_the_plan_and_vary():
    """The trajectory classifier of the report recovers the planned decision, and every
    kind of decision occurs."""
    agree, planned = 0, Counter()
    n = 24
    for index in range(n):
        world = generate(11, "train", index).world
        found = classify_manoeuvre(world.positions[world.focal], world.headings[world.focal])
        agree += found == world.manoeuvre
        planned[world.manoeuvre] += 1
    assert agree >= 0.8 * n
    assert {"left", "straight", "right"} <= set(planned)
    assert planned["lane_change_left"] + planned["lane_change_right"] > 0


def _approach_lane(net, xy: np.ndarray) -> int:
    """The non-junction lane segment nearest to ``xy``."""
    best = min((lane for lane in net.lanes.values() if not lane.is_intersection),
               key=lambda lane: np.min(np.linalg.norm(lane.center - xy, axis=1)))
    return best.id


def test_the_same_approach_lane_leads_to_different_exits():
    """Multi-modality: on one junction, focal vehicles from the same approach lane take
    different exits across scenarios."""
    rng = np.random.default_rng(5)
    net = next(n for n in (build_network(rng) for _ in range(50)) if n.kind == "cross")
    exits: dict[int, set[str]] = defaultdict(set)
    for draw in range(30):
        try:
            world = simulate(net, np.random.default_rng([5, draw]))
        except PlanError:
            continue
        xy, heading = world.positions[world.focal], world.headings[world.focal]
        lane = _approach_lane(net, xy[BENCHMARK_OBSERVED - 10])
        exits[lane].add(classify_manoeuvre(xy, heading))
    assert max(len(e) for e in exits.values()) >= 2
    assert {"left", "straight", "right"} <= set().union(*exits.values())


def test_sampling_a_world_is_deterministic():
    a = sample_world(np.random.default_rng(3))[1]
    b = sample_world(np.random.default_rng(3))[1]
    assert np.array_equal(a.positions, b.positions)
    assert a.kinds == b.kinds and a.av == b.av

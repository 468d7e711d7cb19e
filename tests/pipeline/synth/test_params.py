"""World parameters: each one changes what it says, and only that; bad values are refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from shared_fixtures import require

from model.variant import BENCHMARK_OBSERVED
from pipeline.cli import command_parser, main
from pipeline.options import spec_argv
from pipeline.synth.command import SynthSpec
from pipeline.synth.params import (
    DEFAULT_NOISE_RHO,
    DEFAULT_WORLD,
    PRESETS,
    Density,
    Intent,
    Observation,
    WorldParams,
    behaviour_rng,
    check,
    ou_process,
    smooth_process,
)
from pipeline.synth.roads import INBOUND, build_network
from pipeline.synth.scenario import SPLITS, generate, sample_world, scenario_rng
from pipeline.synth.tracks import FRAGMENT, SCORED
from pipeline.synth.traffic import Plan, _leg, _second_thoughts, simulate
from pipeline.synth.writer import write_scenario

SEED = 31
INDICES = range(6)


def worlds(params: WorldParams, indices=INDICES):
    """(default world, world of ``params``) of the same scenarios: the same main stream."""
    for i in indices:
        net, default = sample_world(scenario_rng(SEED, "val", i))
        _, other = sample_world(scenario_rng(SEED, "val", i), build_network, params,
                                behaviour_rng(SEED, SPLITS.index("val"), i))
        yield net, default, other


def tables(params: WorldParams, indices=INDICES):
    return [generate(SEED, "val", i, params).table.to_pydict() for i in indices]


def test_ou_process_has_its_std_and_correlation_time():
    x = ou_process(np.random.default_rng(0), (400, 600), 0.5, 2.0)
    assert x.std() == pytest.approx(0.5, rel=0.03)
    lag = 20  # 2 s at 10 Hz: correlation e^-1
    r = np.mean(x[:, lag:] * x[:, :-lag]) / x.var()
    assert r == pytest.approx(np.exp(-1), abs=0.03)


def test_the_default_noise_coefficient_is_exact():
    assert DEFAULT_WORLD.observation.noise_rho == DEFAULT_NOISE_RHO
    assert Observation(noise_time=3.0).noise_rho == pytest.approx(np.exp(-0.1 / 3.0))


def test_simulate_refuses_parameters_without_their_stream():
    net = build_network(np.random.default_rng(0))
    with pytest.raises(ValueError, match="second stream"):
        simulate(net, np.random.default_rng(0), WorldParams(intent=Intent(speed_drift=0.1)))


def test_wander_moves_vehicles_off_their_path_and_nothing_else():
    params = WorldParams(observation=Observation(wander=0.3))
    offsets = []
    for _, default, other in worlds(params):
        diff = np.linalg.norm(other.positions - default.positions, axis=-1)
        vehicles = np.array([k in ("vehicle", "bus", "motorcyclist") for k in default.kinds])
        vehicles[len(default.moving) - (~default.moving).sum():] = False  # parked, static
        assert np.all(diff[~vehicles] == 0.0)
        # A process in distance travelled: a car that stands keeps its offset.
        standing = vehicles & ~default.moving
        assert np.all(np.ptp(diff[standing], axis=1) < 0.01)
        offsets.append(diff[vehicles & default.moving].ravel())
    rms = np.sqrt(np.mean(np.concatenate(offsets) ** 2))
    assert 0.15 < rms < 0.5


def test_heading_bias_is_constant_within_a_track():
    params = WorldParams(observation=Observation(heading_bias=2.0))
    base, biased = tables(DEFAULT_WORLD, range(3)), tables(params, range(3))
    per_track = []
    for a, b in zip(base, biased, strict=True):
        d = np.angle(np.exp(1j * (np.array(b["heading"]) - np.array(a["heading"]))))
        track = np.array(a["track_id"])
        kinds = np.array(a["object_type"])
        for tid in np.unique(track[kinds == "vehicle"]):
            rows = track == tid
            assert np.ptp(d[rows]) < 1e-9  # no drift asked: one error per track
            per_track.append(d[rows][0])
    assert np.degrees(np.std(per_track)) == pytest.approx(2.0, rel=0.35)


def test_velocity_from_positions_is_their_finite_difference():
    params = WorldParams(observation=Observation(velocity_from_positions=True, noise_scale=0.5))
    table = tables(params, range(1))[0]
    track = np.array(table["track_id"])
    rows = track == table["focal_track_id"][0]
    xy = np.stack([table["position_x"], table["position_y"]], 1)[rows]
    v = np.stack([table["velocity_x"], table["velocity_y"]], 1)[rows]
    assert np.allclose(v, np.gradient(xy, 0.1, axis=0))


def test_noise_scale_zero_records_the_true_states():
    params = WorldParams(observation=Observation(noise_scale=0.0))
    scenario = generate(SEED, "val", 0, params)
    table = scenario.table.to_pydict()
    focal = np.array(table["track_id"]) == table["focal_track_id"][0]
    xy = np.stack([table["position_x"], table["position_y"]], 1)[focal]
    assert np.allclose(xy, scenario.world.positions[scenario.world.focal])


def test_speed_drift_changes_speeds_and_stop_and_go_stops_movers():
    drift = WorldParams(intent=Intent(speed_drift=0.2))
    # Where the same traffic was drawn (a redrawn plan changes everything).
    changed = [np.abs(o.velocities - d.velocities).max() for _, d, o in worlds(drift)
               if o.positions.shape == d.positions.shape]
    assert len(changed) >= 2 and min(changed) > 0.5

    def stops(world) -> int:
        speed = np.linalg.norm(world.velocities, axis=-1)[:len(world.kinds)]
        movers = [i for i, k in enumerate(world.kinds) if k in ("vehicle", "bus")
                  and world.moving[i]]
        # Stopped, then driving again at some speed.
        return sum(bool(np.any((speed[i, :-30] < 0.2) & (speed[i, 30:] > 3.0)))
                   for i in movers)

    go = WorldParams(intent=Intent(stop_and_go=1.0))
    pairs = [(stops(d), stops(o)) for _, d, o in worlds(go)]
    assert sum(o for _, o in pairs) > 2 * sum(d for d, _ in pairs) + 3


def test_an_aborted_lane_change_turns_back():
    net = build_network(np.random.default_rng(3))
    arm = net.arms[0]
    full = _leg(arm, 10.0, 90.0, 0.0, 3.5, (30.0, 70.0))
    back = _leg(arm, 10.0, 90.0, 0.0, 3.5, (30.0, 70.0), abort=0.5)
    straight = _leg(arm, 10.0, 90.0, 0.0, 0.0, None)
    lateral = np.linalg.norm(back - straight, axis=1)
    assert np.allclose(back[-1], straight[-1]) and not np.allclose(full[-1], straight[-1])
    assert lateral.max() == pytest.approx(0.5 * 3.5, rel=0.02)


def test_second_thoughts_abort_lane_changes_and_give_junction_movers_a_first_exit():
    for seed in range(20):
        net = build_network(np.random.default_rng(seed))
        if net.kind != "road":
            break
    a = next(i for i, arm in enumerate(net.arms)
             if arm.lanes(INBOUND) and net.exits(i, arm.lanes(INBOUND)[0].index))
    slot = net.arms[a].lanes(INBOUND)[0].index
    exits = net.exits(a, slot)
    plans = [Plan(a, INBOUND, slot, 50.0, connector=exits[0]) for _ in range(30)]
    params = WorldParams(intent=Intent(late_decision=1.0))
    _second_thoughts(net, plans, params, np.random.default_rng(0))
    firsts = [p.first_connector for p in plans]
    if len({c.turn for c in exits}) > 1:
        assert all(f is not None and f.turn != exits[0].turn and f.slot_in == slot
                   for f in firsts)
    else:
        assert all(f is None for f in firsts)


def test_density_caps_and_scoring():
    crowded = WorldParams(density=Density(movers=10, pedestrians=(0, 0), parked=0, statics=0,
                                          occluded=0.0))
    for _, _, world in worlds(crowded, range(3)):
        assert sum(k in ("vehicle", "bus", "motorcyclist") for k in world.kinds) <= 10
        assert "pedestrian" not in world.kinds and "static" not in world.kinds
    still = WorldParams(density=Density(score_stationary=True, parked=12))
    scored_still = 0
    for table in tables(still):
        track = np.array(table["track_id"])
        cat = np.array(table["object_category"])
        for tid in np.unique(track[cat == SCORED]):
            rows = track == tid
            x, y = np.array(table["position_x"])[rows], np.array(table["position_y"])[rows]
            scored_still += np.hypot(x - x[0], y - y[0]).max() < 1.0
    assert scored_still > 0
    fragments = [(np.array(t["object_category"]) == FRAGMENT).mean()
                 for t in tables(WorldParams(density=Density(occluded=1.0)))]
    default = [(np.array(t["object_category"]) == FRAGMENT).mean() for t in tables(DEFAULT_WORLD)]
    assert np.mean(fragments) > np.mean(default)

    def tracks(params: WorldParams) -> float:
        return np.mean([len(set(t["track_id"])) for t in tables(params)])

    wide = tracks(WorldParams(density=Density(sensor_range=(120.0, 120.0))))
    kerbs = tracks(WorldParams(density=Density(sensor_range=(120.0, 120.0), parked=80,
                                               parking_reach=300.0)))
    assert kerbs > wide + 2 and wide > tracks(DEFAULT_WORLD) + 2


@pytest.mark.parametrize(("params", "match"), [
    (WorldParams(intent=Intent(stop_and_go=1.5)), "--stop-and-go must be a share"),
    (WorldParams(observation=Observation(wander_length=0.0)), "--wander-length must be > 0"),
    (WorldParams(observation=Observation(wander=-1.0)), "--wander must be >= 0"),
    (WorldParams(density=Density(pedestrians=(5, 2))), "--pedestrians must be two counts"),
    (WorldParams(density=Density(movers=1)), "--movers must be >= 2"),
    (WorldParams(density=Density(occluded=2.0)), "--occluded must be a share"),
])
def test_bad_parameters_are_refused(params, match):
    with pytest.raises(ValueError, match=match):
        check(params)


def test_synth_records_the_world_and_resumes_only_the_same_one(tmp_path, capsys):
    out = tmp_path / "w"
    args = ["synth", "--out", str(out), "--train", "0", "--val", "2", "--test", "0",
            "--workers", "1", "--seed", str(SEED)]
    assert main([*args, "--wander", "0.2", "--pedestrians", "1", "4"]) == 0
    record = json.loads((out / "synth.json").read_text())
    assert record["world"]["observation"]["wander"] == 0.2
    assert record["world"]["density"]["pedestrians"] == [1, 4]
    assert WorldParams.from_record(record["world"]) == WorldParams(
        observation=Observation(wander=0.2), density=Density(pedestrians=(1, 4)))
    assert main([*args, "--wander", "0.2", "--pedestrians", "1", "4"]) == 0
    assert "2 already there" in capsys.readouterr().out
    assert main([*args, "--wander", "0.3"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tempens synth: error:") and "observation.wander 0.2 there" in err
    plain = tmp_path / "plain"
    assert main(["synth", "--out", str(plain), "--train", "0", "--val", "1", "--test", "0",
                 "--workers", "1"]) == 0
    assert "world" not in json.loads((plain / "synth.json").read_text())
    assert main(["synth", "--format", "av1", "--out", str(tmp_path / "av1"), "--train", "1",
                 "--val", "0", "--test", "0", "--workers", "1", "--wander", "0.1"]) == 2
    assert "--format av2 only" in capsys.readouterr().err


def test_a_track_history_still_ends_where_the_benchmark_observes():
    """Changed intent keeps the focal's decision in the future (the planner's check)."""
    params = WorldParams(intent=Intent(late_decision=1.0, stop_and_go=0.5, speed_drift=0.1))
    for i in INDICES:
        world = generate(SEED, "val", i, params).world
        assert world.decision_step >= BENCHMARK_OBSERVED


def test_a_world_spec_round_trips_through_its_command_line():
    """repro records a synth stage by its argv: every world field must survive it."""
    world = WorldParams(Intent(late_decision=0.3), Observation(velocity_from_positions=True),
                        Density(pedestrians=(2, 9), mean_gap=(3.0, 12.0)))
    spec = SynthSpec(Path("w"), seed=5, train=3, val=1, test=0, world=world)
    parser = command_parser("synth")
    assert SynthSpec.from_args(parser.parse_args(spec_argv(parser, spec))) == spec
    plain = SynthSpec(Path("w"), seed=5)
    assert SynthSpec.from_args(parser.parse_args(spec_argv(parser, plain))) == plain


def test_smooth_process_has_its_std_and_a_smooth_rate():
    x = smooth_process(np.random.default_rng(0), (300, 800), 0.5, 1.0)
    rough = ou_process(np.random.default_rng(0), (300, 800), 0.5, 1.0)
    assert x.std() == pytest.approx(0.5, rel=0.05)
    # Second differences of a smooth path are tiny beside its first; an OU's are not.
    assert np.diff(x, 2).std() < 0.2 * np.diff(x).std()
    assert np.diff(rough, 2).std() > np.diff(rough).std()


def test_the_av2_like_preset_is_inside_every_band_of_the_fixtures(tmp_path):
    """issue 43's done-when: synth-report of an av2-like world has every figure in band."""
    fixtures = require("av2-fixtures")
    out = tmp_path / "w"
    assert main(["synth", "--world", "av2-like", "--out", str(out), "--train", "0",
                 "--val", "40", "--test", "0", "--seed", "977", "--workers", "1"]) == 0
    report = tmp_path / "likeness.json"
    assert main(["synth-report", "--root", str(out), "--fixtures", str(fixtures),
                 "--out", str(tmp_path / "gallery.png"), "--gallery", "1",
                 "--json", str(report)]) == 0
    rows = json.loads(report.read_text())
    assert rows["synthetic"]["scenarios"] == 40 and rows["outside"] == []
    default = WorldParams.from_record(json.loads((out / "synth.json").read_text())["world"])
    assert default == PRESETS["av2-like"]


def test_intent_events_are_recorded_beside_the_scenario_and_match_the_motion(tmp_path):
    params = WorldParams(Intent(abort_lane_change=1.0, late_decision=1.0, stop_and_go=1.0))
    kinds = set()
    halted = 0
    for i in range(4):
        scenario = generate(SEED, "val", i, params)
        write_scenario(tmp_path, "val", scenario)
        sid = scenario.scenario_id
        on_disk = json.loads((tmp_path / "val" / sid / f"behaviour_{sid}.json").read_text())
        assert on_disk == scenario.behaviour
        table = scenario.table.to_pydict()
        tracks = np.array(table["track_id"])
        steps = np.array(table["timestep"])
        speed = np.hypot(table["velocity_x"], table["velocity_y"])
        assert set(on_disk) <= set(tracks)
        for tid, events in on_disk.items():
            kinds |= set(events)
            if "stop" in events:
                first, last = events["stop"]
                rows = (tracks == tid) & (steps >= first) & (steps < last)
                if rows.sum() > 25:  # a halt of 1-5 s whose end the window holds
                    halted += speed[rows][-5:].min() < 0.3
    assert {"stop", "late_decision"} <= kinds
    assert halted > 0
    default = generate(SEED, "val", 0)
    assert default.behaviour is None and default.world.events == {}

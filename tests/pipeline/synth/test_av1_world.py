"""``tempens synth --format av1``: a tiny AV1 world read back with ``pipeline.av1.reader``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.av1 import schema
from pipeline.av1.reader import read_city_map, read_split
from pipeline.cli import command_parser, main
from pipeline.options import spec_argv
from pipeline.synth.av1 import city as av1_city
from pipeline.synth.av1.sequence import DECISION_DELAY, generate
from pipeline.synth.av1.writer import MAP_DIR, run_batch, sequence_path, write_city_maps
from pipeline.synth.command import SynthSpec, parameters, prepare_output
from pipeline.synth.geometry import resample, wrap

SEED = 7
#: Sequences per AV1 split, given as --train, --val, --test.
COUNTS = {"train": 4, "val": 2, "test_obs": 2}
#: How far from a lane centreline a track may lie (m): vehicles drive on them (a lane change
#: passes half a lane width off), people walk on sidewalks and objects stand beyond the kerb.
VEHICLE_OFF_LANE, ANY_OFF_LANE = 2.5, 12.0


def _argv(root: Path, scheduler: str) -> list[str]:
    return ["synth", "--format", "av1", "--out", str(root), "--seed", str(SEED),
            "--train", str(COUNTS["train"]), "--val", str(COUNTS["val"]),
            "--test", str(COUNTS["test_obs"]), "--batch-size", "2", "--scheduler", scheduler]


def _snapshot(root: Path) -> dict[Path, tuple[bytes, int]]:
    return {p.relative_to(root): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def av1_root(tmp_path_factory: pytest.TempPathFactory, scheduler: str) -> Path:
    """A world of 8 sequences written by ``tempens synth --format av1`` through the cluster."""
    root = tmp_path_factory.mktemp("synth-av1") / "av1-synth"
    assert main(_argv(root, scheduler)) == 0
    return root


@pytest.fixture(scope="module")
def city_maps(av1_root: Path) -> dict:
    return {c: read_city_map(av1_root / MAP_DIR, c) for c in schema.CITIES}


def test_splits_read_back_without_failures(av1_root):
    assert json.loads((av1_root / "synth.json").read_text()) == parameters(SEED, COUNTS, "av1")
    for split, count in COUNTS.items():
        read = read_split(av1_root, split)
        assert read.failures == []
        assert len(read.sequences) == count
        steps = schema.SPLITS[split].num_steps
        for seq in read.sequences:
            assert seq.num_steps == steps
            assert list(seq.object_type).count(schema.FOCAL_TYPE) == 1
            assert seq.track_id[seq.av_index] == schema.AV_TRACK_ID
            # The AGENT and the AV span the file; nothing is observed past it.
            assert seq.observed[[seq.focal_index, seq.av_index], :steps].all()
            assert not seq.observed[:, steps:].any()
            assert seq.num_tracks > 2


def test_city_maps_load_as_one_lane_graph_per_city(av1_root, city_maps):
    for city, lanes in city_maps.items():
        assert lanes.city_id == schema.CITIES[city].city_id
        assert len(set(lanes.lane_id.tolist())) == lanes.num_lanes > 500
        # Every reference stays inside the map, and the graph reads the same both ways.
        succ, pred = lanes.edges("successor"), lanes.edges("predecessor")
        assert succ.shape[1] == sum(map(len, lanes.successors)) > 0
        assert {tuple(e) for e in succ.T} == {(b, a) for a, b in pred.T}
        left, right = lanes.edges("left"), lanes.edges("right")
        assert {tuple(e) for e in left.T} == {(b, a) for a, b in right.T}
        assert set(lanes.turn_direction) == set(schema.TURN_DIRECTIONS)
        assert lanes.is_intersection.any() and (lanes.has_traffic_control
                                                == lanes.is_intersection).all()
        # The SE(2) table puts the whole city on the raster's non-negative pixels.
        pixels = lanes.city_to_image(np.concatenate(lanes.centerlines))
        assert pixels.min() >= av1_city.RASTER_MARGIN - 1
        names = schema.city_map_files(schema.CITIES[city])
        boxes = np.load(av1_root / MAP_DIR / names.halluc_bbox_table)
        index = json.loads((av1_root / MAP_DIR / names.tableidx_to_laneid).read_text())
        assert boxes.shape == (lanes.num_lanes, 4) and (boxes[:, :2] < boxes[:, 2:]).all()
        assert [index[str(i)] for i in range(len(index))] == lanes.lane_id.tolist()


def test_tracks_lie_on_the_city_lanes(av1_root, city_maps):
    trees = {c: cKDTree(np.concatenate([resample(line, 0.5) for line in m.centerlines]))
             for c, m in city_maps.items()}
    checked = 0
    for split in COUNTS:
        for seq in read_split(av1_root, split).sequences:
            tree = trees[seq.city]
            off, _ = tree.query(seq.position[seq.observed])
            assert off.max() < ANY_OFF_LANE, seq.seq_id
            for track in (seq.focal_index, seq.av_index):
                off, _ = tree.query(seq.position[track, :seq.num_steps])
                assert off.max() < VEHICLE_OFF_LANE, (seq.seq_id, seq.track_id[track])
            checked += 1
    assert checked == sum(COUNTS.values())


def test_same_seed_gives_byte_identical_files(tmp_path, av1_root):
    # In-process writing reproduces what the Dask workers wrote, byte for byte.
    write_city_maps(str(tmp_path), SEED)
    for split, count in COUNTS.items():
        run_batch(str(tmp_path), SEED, split, 0, count)
    mine = {p.relative_to(tmp_path): p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    theirs = {p: data for p, (data, _) in _snapshot(av1_root).items() if p.name != "synth.json"}
    assert mine == theirs


def test_indices_splits_and_seeds_give_other_sequences(av1_root):
    files = [sequence_path(av1_root, split, i) for split, n in COUNTS.items() for i in range(n)]
    assert len({p.name for p in files}) == len(files)  # seq ids unique across splits
    assert len({p.read_bytes() for p in files}) == len(files)
    assert not generate(SEED + 1, "train", 0).table.equals(generate(SEED, "train", 0).table)


def test_rerun_over_a_finished_world_writes_nothing(av1_root, scheduler, capsys):
    before = _snapshot(av1_root)
    assert main(_argv(av1_root, scheduler)) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("synth: 8 sequences (train 4, val 2, test_obs 2; 2 city maps, "
                           "2 already there) in ")
    assert "8 already there" in line and line.endswith(f"-> {av1_root}")
    assert _snapshot(av1_root) == before
    # A sequence lost mid-write (only its hidden temporary file left) is written again.
    victim = sequence_path(av1_root, "train", 1)
    victim.unlink()
    (victim.parent / f".{victim.name}.tmp-0123").write_text("half")
    result = run_batch(str(av1_root), SEED, "train", 0, COUNTS["train"])
    assert (result.written, result.skipped) == (1, COUNTS["train"] - 1)
    assert victim.read_bytes() == before[victim.relative_to(av1_root)][0]


def test_focal_decision_lies_in_the_future_and_varies():
    turns = {}
    for index in range(12):
        seq = generate(SEED, "val", index)
        world = seq.world
        delay = world.decision_step - seq.window - schema.OBSERVED_STEPS
        assert DECISION_DELAY[0] <= delay <= DECISION_DELAY[1]
        rows = seq.table.filter(seq.table.column("OBJECT_TYPE").to_numpy(zero_copy_only=False)
                                == schema.FOCAL_TYPE)
        xy = np.stack([rows.column("X").to_numpy(), rows.column("Y").to_numpy()], axis=1)
        assert xy.shape == (schema.TOTAL_STEPS, 2)
        before = xy[schema.OBSERVED_STEPS - 1] - xy[schema.OBSERVED_STEPS - 5]
        after = xy[-1] - xy[-5]
        turn = float(np.degrees(wrap(np.arctan2(after[1], after[0])
                                     - np.arctan2(before[1], before[0]))))
        turns[index] = (world.manoeuvre, turn)
        # A turn at the junction already shows in the 3 s future.
        if world.manoeuvre in ("left", "right"):
            assert (turn > 20.0) if world.manoeuvre == "left" else (turn < -20.0), turns[index]
    assert len({m for m, _ in turns.values()}) >= 3, turns


def test_spec_round_trips_and_formats_are_not_mixed(tmp_path):
    spec = SynthSpec(Path("w/av1"), seed=3, train=5, val=1, test=2, format="av1")
    parser = command_parser("synth")
    args = parser.parse_args(spec_argv(parser, spec))
    assert SynthSpec.from_args(args) == spec
    assert SynthSpec.from_args(parser.parse_args(["--format", "av1"])).out.name == "av1-synth"
    out = tmp_path / "world"
    prepare_output(out, 3, {"train": 1, "val": 0, "test_obs": 0}, "av1")
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_dir()) == [
        "map_files", "test_obs", "test_obs/data", "train", "train/data", "val", "val/data"]
    with pytest.raises(ValueError, match="av1-motion-forecasting"):
        prepare_output(out, 3, {"train": 1, "val": 0, "test": 0})

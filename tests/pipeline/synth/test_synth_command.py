"""``tempens synth``: determinism, resuming, and refusing bad arguments without output."""

from __future__ import annotations

import json
import uuid

import pytest

from pipeline.cli import main
from pipeline.synth.command import parameters, prepare_output
from pipeline.synth.scenario import NAMESPACE, generate, scenario_id
from pipeline.synth.writer import run_batch, write_scenario


def _snapshot(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_byte_identical_files(tmp_path, synth_root, scenario_files):
    # In-process generation reproduces what the Dask workers wrote, byte for byte.
    for split, index in (("train", 4), ("val", 0), ("test", 2)):
        scenario = generate(7, split, index)
        write_scenario(tmp_path, split, scenario)
        mine = scenario_files(tmp_path / split / scenario.scenario_id)
        theirs = scenario_files(synth_root / split / scenario.scenario_id)
        for a, b in zip(mine, theirs, strict=True):
            assert a.read_bytes() == b.read_bytes()


def test_other_seeds_give_other_worlds():
    a, b = generate(7, "train", 0), generate(8, "train", 0)
    assert a.scenario_id != b.scenario_id
    assert a.map_json != b.map_json


def test_scenario_ids_are_uuids_of_seed_split_and_index(synth_root):
    ids = {p.name for p in (synth_root / "val").iterdir()}
    assert ids == {scenario_id(7, "val", i) for i in range(3)}
    assert scenario_id(7, "val", 0) == str(uuid.uuid5(NAMESPACE, "7/val/0"))
    assert len({scenario_id(7, s, 0) for s in ("train", "val", "test")}) == 3


def test_rerun_with_the_same_parameters_resumes(tmp_path, synth_root, synth_args, capsys):
    before = _snapshot(synth_root)
    assert main(["synth", "--out", str(synth_root), *synth_args]) == 0
    assert "19 already there" in capsys.readouterr().out
    assert _snapshot(synth_root) == before
    # An interrupted run lost one scenario half-way through writing it: it gets rewritten.
    victim = next(p for p in (synth_root / "train").iterdir())
    for f in victim.iterdir():
        f.unlink()
    victim.rmdir()
    partial = synth_root / "train" / f".tmp-{victim.name}"
    partial.mkdir()
    (partial / "half-written").write_text("")
    result = run_batch(str(synth_root), 7, "train", 0, 12)
    assert (result.written, result.skipped) == (1, 11)
    assert _snapshot(synth_root) == before


def test_summary_line_reports_throughput(tmp_path, synth_args, capsys):
    out = tmp_path / "tiny"
    args = list(synth_args)
    for split, count in (("train", "2"), ("val", "0"), ("test", "1")):
        args[args.index(f"--{split}") + 1] = count
    assert main(["synth", "--out", str(out), *args]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("synth: 3 scenarios (train 2, val 0, test 1) in ")
    assert "scenarios/s" in line and line.endswith(f"-> {out}")
    assert json.loads((out / "synth.json").read_text()) == parameters(
        7, {"train": 2, "val": 0, "test": 1})


@pytest.mark.parametrize("bad", [["--train", "-1"], ["--val", "-5"], ["--seed", "-3"],
                                 ["--batch-size", "0"]])
def test_bad_counts_fail_without_output(tmp_path, bad, capsys):
    out = tmp_path / "never"
    assert main(["synth", "--out", str(out), *bad]) == 2
    assert "error" in capsys.readouterr().err
    assert not out.exists()


def test_unwritable_output_fails_without_output(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    for out in (blocker / "world", "/proc/tempens-synth/x"):
        assert main(["synth", "--out", str(out), "--train", "1", "--val", "0", "--test", "0"]) == 2
        assert "cannot write" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]
    with pytest.raises(ValueError, match="not a writable directory"):
        prepare_output(blocker / "world", 1, {"train": 1, "val": 0, "test": 0})


def test_existing_output_with_another_seed_is_refused(synth_root, capsys):
    before = _snapshot(synth_root)
    assert main(["synth", "--out", str(synth_root), "--seed", "8", "--train", "12", "--val",
                 "3", "--test", "4"]) == 2
    assert "generated with seed 7" in capsys.readouterr().err
    with pytest.raises(ValueError, match="not seed 7, counts"):
        prepare_output(synth_root, 7, {"train": 13, "val": 3, "test": 4})
    assert _snapshot(synth_root) == before


def test_foreign_folder_is_refused(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="holds no synth.json"):
        prepare_output(tmp_path, 1, {"train": 1, "val": 0, "test": 0})
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"]


def test_grow_adds_the_new_indices_and_keeps_the_rest(tmp_path, capsys):
    small, big = tmp_path / "small", tmp_path / "big"
    assert main(["synth", "--out", str(small), "--seed", "5", "--train", "2", "--val", "1",
                 "--test", "0"]) == 0
    kept = _snapshot(small)
    assert main(["synth", "--out", str(small), "--seed", "5", "--train", "2", "--val", "3",
                 "--test", "0"]) == 2  # without --grow another count is refused
    assert "--grow extends it" in capsys.readouterr().err
    assert main(["synth", "--out", str(small), "--seed", "5", "--train", "2", "--val", "3",
                 "--test", "0", "--grow"]) == 0
    assert main(["synth", "--out", str(big), "--seed", "5", "--train", "2", "--val", "3",
                 "--test", "0"]) == 0
    grown = _snapshot(small)
    assert all(grown[path] == data for path, data in kept.items() if path.name != "synth.json")
    assert grown == _snapshot(big)  # the same world as one generated at the larger size
    assert json.loads((small / "synth.json").read_text())["counts"]["val"] == 3


@pytest.mark.parametrize("counts", [{"train": 1, "val": 3, "test": 0},  # a smaller split
                                    {"train": 2, "val": 3}])  # another set of splits
def test_grow_refuses_to_shrink_or_change_the_world(tmp_path, counts):
    root = tmp_path / "world"
    prepare_output(root, 5, {"train": 2, "val": 1, "test": 0})
    before = _snapshot(root)
    with pytest.raises(ValueError, match="holds a world generated with seed 5"):
        prepare_output(root, 5, counts, grow=True)
    with pytest.raises(ValueError, match="holds a world generated with seed 5"):
        prepare_output(root, 6, {"train": 2, "val": 3, "test": 0}, grow=True)
    assert _snapshot(root) == before

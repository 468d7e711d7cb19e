"""The shard pipeline end to end: Dask run, manifest, failures, resume after SIGKILL, reader."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
from av2_testing import FIXTURES, REPO, copy_scenario, replicate_fixtures

from model.errors import InputError
from model.variant import V40_70, V50_60
from pipeline.cli import main
from pipeline.shards import schema
from pipeline.shards.reader import ShardFormatError, ShardStore, WindowDataset
from pipeline.shards.scenario import MAP_FIELDS, load_scenario
from pipeline.shards.windows import cut_window


def build_root(root: Path, copies: int, broken: bool = True) -> list[str]:
    """A val split of ``copies`` replicas of each fixture, plus one truncated parquet."""
    ids = replicate_fixtures(root / "val", copies)
    if broken:
        bad = copy_scenario(sorted(FIXTURES.iterdir())[0], root / "val",
                            "00000000-dead-beef-0000-000000000000")
        parquet = bad / f"scenario_{bad.name}.parquet"
        parquet.write_bytes(parquet.read_bytes()[:500])
    return ids


def tree_bytes(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


def stored_rows(out: Path) -> dict[str, tuple[dict, dict]]:
    """Every scenario's scene row and map row as the shards of ``out`` store them."""
    maps = {}
    for path in sorted((out / "val").glob("maps-*.parquet")):
        maps.update({row["map_id"]: row for row in pq.read_table(path).to_pylist()})
    rows = {}
    for path in sorted((out / "val").glob("shard-*.parquet")):
        for row in pq.read_table(path).to_pylist():
            rows[row["scenario_id"]] = (row, maps[row["map_id"]])
    return rows


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """One uninterrupted run on a 2-process LocalCluster."""
    base = tmp_path_factory.mktemp("shards")
    build_root(base / "av2", copies=2)
    out = base / "shards"
    rc = main(["shards", "--root", str(base / "av2"), "--out", str(out), "--workers", "2",
               "--batch-size", "3"])
    assert rc == 0
    return base, out


def test_manifest_counts_and_failures(built, capsys):
    _, out = built
    manifest = json.loads((out / "val" / "manifest.json").read_text())
    assert manifest["num_scenarios"] == 8
    assert len(manifest["shards"]) == 3  # 9 planned scenarios in batches of 3
    assert manifest["windows"] == {"50_60": 8, "40_70": 8}
    [failure] = manifest["failures"]
    assert failure["scenario_id"].startswith("00000000-dead")
    assert failure["file"].endswith(".parquet") and failure["variant"] is None
    every_source = [s for shard in manifest["shards"] for s in shard["sources"].values()]
    assert all(set(s) == {"parquet", "map"} for s in every_source)
    assert not list((out / "val").glob(".*tmp*"))


def test_reader_windows_equal_direct_cut(built):
    base, out = built
    dataset = WindowDataset(out, "val", V50_60)
    assert len(dataset) == 8 * V50_60.num_frames
    for i in (0, 13, len(dataset) - 1):
        scene = dataset[i]
        sid = str(scene["scenario_id"])
        direct = cut_window(load_scenario(base / "av2" / "val" / sid),
                            V50_60.num_historical_steps, V50_60.num_future_steps,
                            int(scene["current_step"]))
        assert set(direct) <= set(scene)
        for key, value in direct.items():
            np.testing.assert_array_equal(scene[key], value, err_msg=key)
    assert {int(c) for _, c in WindowDataset(out, "val", V40_70).index} == set(V40_70.frame_steps)


def test_shards_reproduce_the_reference(built, parity_features):
    """The acceptance arrays, exactly, from every replica as the shards store it."""
    _, out = built
    store = ShardStore(out, "val")
    fixture_of = {str(uuid.uuid5(uuid.NAMESPACE_URL, f"{f.name}/{i}")): f.name
                  for f in FIXTURES.iterdir() for i in range(2)}
    for index, scenario_id in enumerate(store.scenario_ids):
        expected = parity_features(fixture_of[scenario_id])
        for key, value in cut_window(store.record(index), 50, 60, 49).items():
            assert value.dtype == expected[key].dtype, key
            np.testing.assert_array_equal(value, expected[key], err_msg=key)


def test_shards_store_each_map_once(built):
    """Replicas share their fixture's map: a shard's map table holds each distinct map once,
    and the store hands the scenarios of one map the same arrays and features."""
    _, out = built
    store = ShardStore(out, "val")
    shared = 0
    for s, shard in enumerate(store.manifest["shards"]):
        scenes = pq.read_table(out / "val" / shard["file"])
        maps = pq.read_table(out / "val" / shard["maps_file"])
        sources = [shard["sources"][sid]["map"] for sid in shard["scenarios"]]
        assert maps.num_rows == len(set(sources))
        assert set(maps.column("map_id").to_pylist()) == set(scenes.column("map_id").to_pylist())
        first_of: dict[str, int] = {}
        for row, key in enumerate(scenes.column("map_id").to_pylist()):
            first = first_of.setdefault(key, row)
            if first != row:
                a, b = store._first[s] + first, store._first[s] + row
                assert sources[first] == sources[row]
                assert store.record(b).lane_points is store.record(a).lane_points
                assert store.record(b).map_features is store.record(a).map_features
                shared += 1
    assert shared  # three of the four fixtures share a map


def test_shards_are_plain_parquet(built):
    """Any Parquet reader opens a shard; docs/running.md's one-liners run; the schema is the
    documented one; the failure table is a frame too."""
    _, out = built
    manifest = json.loads((out / "val" / "manifest.json").read_text())
    path = out / "val" / manifest["shards"][0]["file"]
    agents = pl.read_parquet(path).select("scenario_id", pl.col("track_id").list.len())
    assert agents.height == len(manifest["shards"][0]["scenarios"])
    assert agents["track_id"].min() > 0
    assert pq.read_schema(path).equals(schema.SCENE_SCHEMA, check_metadata=False)
    maps = pq.read_schema(out / "val" / manifest["shards"][0]["maps_file"])
    assert maps.names == ["map_id", *MAP_FIELDS]
    turning = (pl.read_parquet(out / "val" / "shard-*.parquet", glob=True)
               .explode("obs_track", "heading")
               .filter(pl.col("obs_track") == pl.col("focal_index"))
               .group_by("scenario_id")
               .agg(turn=(pl.col("heading").last() - pl.col("heading").first()).abs()))
    assert turning.height == manifest["num_scenarios"]
    failures = pl.read_parquet(out / "val" / "failures.parquet")
    assert failures.height == 1 and failures["reason"][0].startswith("not a readable parquet")


def test_the_documented_one_liners_run(built):
    _, out = built
    readme = (REPO / "docs" / "running.md").read_text()
    section = readme[readme.index("### Shards"):]
    code = section[section.index("```python") + len("```python"):]
    code = code[:code.index("```")].replace("data/shards", str(out))
    lines = code.strip().splitlines()
    assert "polars" in lines[0]
    exec(compile(code, "docs/running.md", "exec"), {})  # noqa: S102 (our own docs)


def test_store_random_access_and_errors(built, tmp_path):
    _, out = built
    store = ShardStore(out, "val")
    assert len(store) == 8 and len(set(store.scenario_ids)) == 8
    assert store.record(5).city == store.record(5).city
    with pytest.raises(ShardFormatError, match="no shard manifest"):
        ShardStore(tmp_path, "val")


def test_rerun_skips_and_is_identical(built):
    base, out = built
    before = tree_bytes(out)
    assert main(["shards", "--root", str(base / "av2"), "--out", str(out), "--workers", "1",
                 "--batch-size", "3", "--strict"]) == 1  # the truncated file makes --strict fail
    assert tree_bytes(out) == before


def test_sigkill_halfway_then_rerun_gives_identical_shards(built, tmp_path):
    base, reference = built
    out = tmp_path / "shards"

    def command(dest: Path) -> list[str]:
        return [sys.executable, "-m", "pipeline.cli", "shards", "--root", str(base / "av2"),
                "--out", str(dest), "--workers", "1", "--batch-size", "1"]

    cmd = command(out)
    proc = subprocess.Popen(cmd, cwd=REPO, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not list((out / "val").glob("shard-*.json")) and time.monotonic() < deadline:
        time.sleep(0.005)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = list((out / "val").glob("shard-*.json"))
    assert done and len(done) < 9, "the run should have been killed halfway"
    assert not (out / "val" / "manifest.json").exists()
    rerun = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    # Same bytes as the uninterrupted run, except shard boundaries (batch size 1 vs 3):
    # compare every scenario's stored rows instead.
    killed, whole = ShardStore(out, "val"), ShardStore(reference, "val")
    assert killed.scenario_ids == whole.scenario_ids
    assert killed.fingerprint != "" and killed.manifest["failures"][0]["reason"]
    assert stored_rows(out) == stored_rows(reference)
    # And an uninterrupted run with the same batch size gives exactly the same files.
    fresh = tmp_path / "fresh"
    subprocess.run(command(fresh), cwd=REPO, check=True, capture_output=True)
    assert tree_bytes(out) == tree_bytes(fresh)


def test_missing_root_is_a_clear_error(tmp_path):
    with pytest.raises(InputError, match="no split folder"):
        main(["shards", "--root", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")])


def test_select_fraction_carves_train_deterministically(tmp_path):
    ids = replicate_fixtures(tmp_path / "av2" / "train", 3)
    out = tmp_path / "shards"
    args = ["shards", "--root", str(tmp_path / "av2"), "--out", str(out), "--workers", "1",
            "--batch-size", "4", "--select-fraction", "0.25"]
    assert main(args) == 0
    train, select = ShardStore(out, "train"), ShardStore(out, "select")
    assert len(select.scenario_ids) == 3  # round(0.25 * 12)
    assert sorted(train.scenario_ids + select.scenario_ids) == sorted(ids)
    assert not set(train.scenario_ids) & set(select.scenario_ids)
    manifest = json.loads((out / "select" / "manifest.json").read_text())
    assert manifest["carved"] == {"from": "train", "into": "select", "fraction": 0.25}
    assert manifest["windows"]["50_60"] == 3  # both variants' windows, as on train
    # The same ids land on the same side in another run, and a scenario's side does not
    # depend on the other scenarios present.
    first = set(select.scenario_ids)
    assert main(args[:4] + [str(tmp_path / "again")] + args[5:]) == 0
    assert set(ShardStore(tmp_path / "again", "select").scenario_ids) == first
    from pipeline.shards.layout import carve
    kept, carved = carve([tmp_path / "av2" / "train" / i for i in ids], 0.25)
    assert {p.name for p in carved} == first and len(kept) == 9


@pytest.mark.parametrize("fraction", ["-0.1", "1.0"])
def test_select_fraction_out_of_range_is_refused(tmp_path, fraction):
    replicate_fixtures(tmp_path / "av2" / "train", 1)
    with pytest.raises(InputError, match="--select-fraction must be in"):
        main(["shards", "--root", str(tmp_path / "av2"), "--out", str(tmp_path / "o"),
              "--select-fraction", fraction])
    assert not (tmp_path / "o").exists()


def test_a_flipped_bit_in_a_shard_page_is_caught_and_named(built, tmp_path):
    """Pages carry CRCs: a flipped bit is an unreadable shard, not a wrong number."""
    import shutil

    _, out = built
    copy = tmp_path / "shards"
    shutil.copytree(out, copy)
    shard = copy / "val" / "shard-00000.parquet"
    data = bytearray(shard.read_bytes())
    data[len(data) // 3] ^= 0x10  # inside the pages (the footer is at the end)
    shard.write_bytes(bytes(data))
    with pytest.raises(ShardFormatError, match="shard-00000.parquet: unreadable shard"):
        ShardStore(copy, "val").record(0)


def test_losing_every_scenario_fails_the_stage(tmp_path):
    """Only a truncated scenario: shards exits 1 with one line and writes no manifest."""
    from model.errors import StageError

    build_root(tmp_path / "av2", copies=0)
    with pytest.raises(StageError, match="every one of its 1 scenarios failed, e.g. "
                                         "00000000-dead") as err:
        main(["shards", "--root", str(tmp_path / "av2"), "--out", str(tmp_path / "shards"),
              "--workers", "1"])
    assert "\n" not in str(err.value)
    assert not (tmp_path / "shards" / "val" / "manifest.json").exists()

"""Damaged cache parts are named by their readers and rebuilt by a rerun of cache-queries;
a cache-queries whose every scenario failed exits 1 and leaves no complete store."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import zarr
from cache_testing import cache_args, checksums

from model.errors import StageError
from pipeline.cache.reader import QueryCache
from pipeline.cache.store import DamagedPartError
from pipeline.cache.writer import part_damage
from pipeline.cli import main
from pipeline.errors import LOST_SHARE, check_losses


def shard_file(store: Path, part: str, array: str) -> Path:
    """The one shard file of ``array`` in ``part`` (each array of a part is one shard)."""
    [path] = [p for p in (store / "parts" / part / array / "c").rglob("*") if p.is_file()]
    return path


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:100])


def flip_a_bit(path: Path) -> None:
    """One bit inside the first chunk's compressed bytes (not the shard index at the end)."""
    data = bytearray(path.read_bytes())
    data[len(data) // 4] ^= 0x10
    path.write_bytes(bytes(data))


@pytest.fixture
def damaged_copy(store, tmp_path) -> Path:
    out = tmp_path / "cache"
    shutil.copytree(store, out / "50_60" / "val.zarr")
    return out


@pytest.mark.parametrize("damage", [truncate, flip_a_bit])
def test_a_reader_names_the_damaged_part(damaged_copy, damage):
    copy = damaged_copy / "50_60" / "val.zarr"
    damage(shard_file(copy, "00001", "mode_queries"))
    assert part_damage(copy / "parts" / "00001") is not None
    assert part_damage(copy / "parts" / "00000") is None
    cache = QueryCache(copy)
    with pytest.raises(DamagedPartError, match="parts/00001: damaged cache part.*"
                                               "cache-queries` again") as err:
        cache.read(list(range(len(cache))))
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("damage", [truncate, flip_a_bit])
def test_a_rerun_rebuilds_what_is_damaged_and_reuses_the_rest(
        store, damaged_copy, base_ckpt, shards, scheduler, capsys, damage):
    copy = damaged_copy / "50_60" / "val.zarr"
    damage(shard_file(copy, "00002", "traj"))
    kept = {p: p.stat().st_mtime_ns for p in (copy / "parts" / "00000").rglob("*")
            if p.is_file()}
    capsys.readouterr()
    assert main(cache_args(damaged_copy, base_ckpt, shards, "--scheduler", scheduler)) == 0
    out = capsys.readouterr().out
    assert "in 4 parts (3 reused, 1 rebuilt)" in out
    assert "rebuilt part 00002: damaged (ValueError" in out
    assert {p: p.stat().st_mtime_ns for p in kept} == kept
    assert checksums(copy) == checksums(store)


def test_every_chunk_carries_a_checksum(store):
    codecs = zarr.open_group(str(store / "parts" / "00000"), mode="r")["mode_queries"].metadata
    inner = codecs.to_dict()["codecs"][0]["configuration"]["codecs"]
    assert [c["name"] for c in inner][-1] == "crc32c"


def test_losing_every_scenario_fails_the_stage(base_ckpt, shards, scheduler, tmp_path):
    """Truncated shard files: every scenario fails to read, the stage exits 1 with one line,
    and no complete (empty) store is left for training to read."""
    cut = tmp_path / "shards"
    shutil.copytree(shards, cut)
    for shard in (cut / "val").glob("shard-*.parquet"):
        truncate(shard)
    with pytest.raises(StageError, match="every one of its 4 scenarios failed, e.g. .*"
                                         "unreadable shard") as err:
        main(cache_args(tmp_path / "cache", base_ckpt, cut, "--scheduler", scheduler))
    assert "\n" not in str(err.value)
    store = tmp_path / "cache" / "50_60" / "val.zarr"
    assert zarr.open_group(str(store), mode="r").attrs["complete"] is False


def test_the_lost_share_rule():
    assert check_losses(0, 100, "") == ""
    assert check_losses(int(LOST_SHARE * 100), 100, "") == ""
    assert "LOST 50% of its scenarios" in check_losses(50, 100, "")
    with pytest.raises(StageError, match="every one of its 3 scenarios failed, e.g. s1"):
        check_losses(3, 3, "s1")

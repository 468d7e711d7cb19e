"""``cache-queries`` end to end: Dask run, resume after SIGKILL, partial rerun, refusals."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zarr
from cache_testing import REPO, cache_args, checksums, make_base

from model.errors import InputError
from pipeline.cache import writer
from pipeline.cache.store import CacheMismatchError
from pipeline.cache.writer import PartTask, build_part
from pipeline.cli import main


def complete_parts(store: Path) -> list[str]:
    parts = store / "parts"
    return sorted(p.name for p in parts.iterdir() if p.is_dir()) if parts.is_dir() else []


def test_store_layout_and_summary(store):
    attrs = zarr.open_group(str(store), mode="r").attrs.asdict()
    assert attrs["complete"] and attrs["num_parts"] == 4 and attrs["failures"] == []
    assert complete_parts(store) == ["00000", "00001", "00002", "00003"]
    assert attrs["num_samples"] == sum(attrs["part_samples"]) > 4  # focal + scored
    assert not (store / ".tmp").exists()
    part = zarr.open_group(str(store / "parts" / "00001"), mode="r")
    for name in ("mode_queries", "traj", "x_pl"):
        array = part[name]
        assert array.shards is not None and array.shards[0] >= array.shape[0]  # one shard
    assert part["traj"].chunks[0] == part["scene"].chunks[0] == attrs["sample_block"]
    assert part["mode_queries"].dtype == "float16" and part["traj"].dtype == "float32"


def test_sigkill_then_rerun_equals_uninterrupted(store, workdir, base_ckpt, shards,
                                                 scheduler, tmp_path):
    args = cache_args(tmp_path, base_ckpt, shards, "--workers", "1")
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", *args], cwd=REPO,
                            start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    killed = tmp_path / "50_60" / "val.zarr"
    try:
        deadline = time.monotonic() + 120
        while not complete_parts(killed) and time.monotonic() < deadline:
            assert proc.poll() is None, "cache-queries ended before it could be killed"
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert 1 <= len(complete_parts(killed)) < 4
    assert zarr.open_group(str(killed), mode="r").attrs["complete"] is False
    assert main([*args[:-2], "--scheduler", scheduler]) == 0
    assert checksums(killed) == checksums(store)


def test_rerun_fills_only_what_is_missing(store, base_ckpt, shards, scheduler, tmp_path,
                                          capsys):
    out = tmp_path / "cache"
    copy = out / "50_60" / "val.zarr"
    shutil.copytree(store, copy)
    shutil.rmtree(copy / "parts" / "00002")
    kept = {p: p.stat().st_mtime_ns for p in (copy / "parts").rglob("*") if p.is_file()}
    capsys.readouterr()
    assert main(cache_args(out, base_ckpt, shards, "--scheduler", scheduler)) == 0
    assert "in 4 parts (3 reused)" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in kept} == kept
    assert checksums(copy) == checksums(store)


def test_refuses_a_store_of_other_inputs(store, workdir, shards, tmp_path):
    out = tmp_path / "cache"
    shutil.copytree(store, out / "50_60" / "val.zarr")
    other = make_base(tmp_path / "other.ckpt", seed=1)
    with pytest.raises(CacheMismatchError, match="base_sha256"):
        main(cache_args(out, other, shards))


def test_variant_without_windows_on_test_is_refused(base_ckpt, shards, tmp_path):
    args = cache_args(tmp_path, base_ckpt, shards)
    args[args.index("val")] = "test"
    with pytest.raises(InputError, match="use 40_70"):
        main(args)


def test_failing_scenario_is_skipped_and_recorded(store, base_ckpt, shards, tmp_path,
                                                  monkeypatch):
    """In-process task over two scenarios, one of which breaks while its windows are cut."""
    attrs = zarr.open_group(str(store), mode="r").attrs.asdict()
    (tmp_path / "parts").mkdir()
    task = PartTask(0, (0, 1), str(shards), "val", "50_60", str(tmp_path), str(base_ckpt),
                    attrs["base_sha256"], "scored", "float16", "cpu", 16, attrs["sample_block"],
                    threads=1)
    bad = writer.shard_store(str(shards), "val").scenario_ids[0]
    cut = writer.cut_window

    def failing_cut(record, *args):
        if record.scenario_id == bad:
            raise ValueError("corrupt record")
        return cut(record, *args)

    monkeypatch.setattr(writer, "cut_window", failing_cut)
    summary = build_part(task)
    assert summary["failures"] == [{"scenario_id": bad, "stage": "prepare",
                                    "reason": "ValueError: corrupt record"}]
    assert summary["num_scenes"] == 1 and summary["num_samples"] > 0
    part = zarr.open_group(str(tmp_path / "parts" / "00000"), mode="r")
    assert part.attrs["failures"] == summary["failures"]
    assert part["mode_queries"].shape[0] == summary["num_samples"]

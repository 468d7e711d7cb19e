"""``tempens bench-agg`` end to end through the console script: the cached and on-the-fly
training steps compared on the smallest scenario with the ``small`` base."""

from __future__ import annotations

import json

import pytest
from online_testing import SMALLEST

from model.errors import InputError
from pipeline.cli import main


def test_bench_agg_writes_json(tmp_path, one_scenario, tempens):
    out = tmp_path / "agg.json"
    no_cache = tmp_path / "no-cache"
    done = tempens("bench-agg", "--size", "small", "--scenarios", one_scenario, "--repeats",
                   "2", "--threads", "1", "--cache", no_cache, "--out", out)
    result = json.loads(out.read_text())
    assert set(result) == {"variant", "agg", "size", "agents", "repeats", "threads", "device",
                           "machine", "batches", "timed_samples", "cached", "on_the_fly",
                           "speedup", "target_speedup", "meets_target", "epoch"}
    assert set(result["machine"]) == {"cpus", "processor", "loadavg_before", "loadavg_after"}
    [batch] = result["batches"]
    assert batch["scenario_id"] == SMALLEST and batch["samples"] > 0
    # The base's forwards are part of the on-the-fly step, and timed apart inside it.
    assert 0 < batch["on_the_fly_base_s"] < batch["on_the_fly_s"]
    assert result["timed_samples"] == 2 * batch["samples"]
    for side in ("cached", "on_the_fly"):
        assert result[side]["samples_per_s"] == pytest.approx(
            result["timed_samples"] / result[side]["seconds"])
    assert result["speedup"] == pytest.approx(
        result["cached"]["samples_per_s"] / result["on_the_fly"]["samples_per_s"])
    assert result["meets_target"] == (result["speedup"] >= result["target_speedup"])
    assert result["epoch"] == {
        "skipped": f"no query cache at {no_cache}/50_60/train.zarr (run cache-queries)"}
    assert done.stdout.rstrip().endswith(f"bench-agg -> {out}")


def test_bench_agg_refuses_zero_repeats(tmp_path):
    with pytest.raises(InputError, match="--repeats must be >= 1, got 0"):
        main(["bench-agg", "--repeats", "0", "--out", str(tmp_path / "agg.json")])
    assert not (tmp_path / "agg.json").exists()

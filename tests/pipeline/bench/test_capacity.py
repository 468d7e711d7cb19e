"""``tempens capacity`` (``pipeline.bench.capacity``): the AV2 projection of benchmark JSONs."""

from __future__ import annotations

import json

import pytest

from model.errors import InputError
from pipeline.bench import capacity
from pipeline.bench.harness import AV2_SPLIT_SCENARIOS

TOTAL = sum(AV2_SPLIT_SCENARIOS.values())


def cache_bench(agents: str, targets: float, cache_s: float,
                per_sample: float = 40_000.0) -> dict:
    build = {"cache_s": cache_s, "num_scenes": 4, "plain_s": 40.0}
    return {"agents": agents, "size": "full", "threads": 1, "variants": {"50_60": {
        "build": build, "shared_over_plain": 0.2,
        "bytes": {"targets_per_scenario": targets, "per_sample": per_sample,
                  "per_scene": 50_000.0}}}}


def write(tmp_path, name: str, data: dict):
    path = tmp_path / name
    path.write_text(json.dumps(data))
    return path


def test_the_projection_scales_each_measured_figure(tmp_path, tempens):
    shards = write(tmp_path, "shards.json", {"disk": {"bytes_per_scenario": 200_000},
                                             "pipeline": {"ms_per_scenario": 36.0}})
    scored = write(tmp_path, "scored.json", cache_bench("scored", 25.0, 8.0))
    focal = write(tmp_path, "focal.json", cache_bench("focal", 1.0, 4.0))
    table = tempens("capacity", "--shards-bench", shards, "--cache-bench", scored,
                    "--cache-bench-focal", focal).stdout
    assert f"{200_000 * TOTAL / 1e9:.1f} GB" in table
    # scored: 25 samples of 40 kB and the scene's 50 kB per scenario; focal: one sample
    assert f"{(25 * 40_000 + 50_000) * TOTAL / 1e9:.0f} GB" in table
    assert f"{(40_000 + 50_000) * TOTAL / 1e9:.0f} GB" in table
    assert f"{2.0 * TOTAL / 3600:.0f} CPU-hours" in table  # 8 s over 4 scenes
    assert "cache on a GPU | not measured | not measured" in table
    # The authors' 80 full passes against 10 x 0.2 for the cache: 40x.
    assert "80 against 2.0 plain-pass equivalents (40x)" in table


def test_focal_bytes_come_from_the_focal_bench_when_one_is_given(tmp_path, tempens):
    shards = write(tmp_path, "shards.json", {"disk": {"bytes_per_scenario": 1},
                                             "pipeline": {"ms_per_scenario": 1.0}})
    scored = write(tmp_path, "scored.json", cache_bench("scored", 25.0, 8.0))
    focal = write(tmp_path, "focal.json", cache_bench("focal", 1.0, 4.0, per_sample=30_000.0))
    without = tempens("capacity", "--shards-bench", shards, "--cache-bench", scored).stdout
    assert f"{(40_000 + 50_000) * TOTAL / 1e9:.0f} GB | `{scored}`" in without
    table = tempens("capacity", "--shards-bench", shards, "--cache-bench", scored,
                    "--cache-bench-focal", focal).stdout
    assert f"{(30_000 + 50_000) * TOTAL / 1e9:.0f} GB | `{focal}`" in table
    assert f"{(25 * 40_000 + 50_000) * TOTAL / 1e9:.0f} GB | `{scored}`" in table


def test_a_missing_or_foreign_json_is_one_line(tmp_path):
    shards = write(tmp_path, "shards.json", {"disk": {"bytes_per_scenario": 1},
                                             "pipeline": {"ms_per_scenario": 1.0}})
    cache = write(tmp_path, "c.json", cache_bench("scored", 2.0, 1.0))
    with pytest.raises(InputError, match="no bench-cache JSON"):
        capacity.capacity_table(shards, tmp_path / "missing.json")
    with pytest.raises(InputError, match="not a bench-shards JSON"):
        capacity.capacity_table(write(tmp_path, "s.json", {"disk": {}}), cache)
    with pytest.raises(InputError, match="not a bench-cache JSON"):
        capacity.capacity_table(shards, write(tmp_path, "v.json", {"variants": {}}))
    with pytest.raises(InputError, match="not a gpu-check JSON"):
        capacity.capacity_table(shards, cache, gpu_check=write(tmp_path, "g.json", {}))
    (tmp_path / "cut.json").write_text('{"disk": ')
    with pytest.raises(InputError, match="not a bench-shards JSON"):
        capacity.capacity_table(tmp_path / "cut.json", cache)

"""``tempens bench-cache`` end to end through the console script, on the shards of the
smallest scenario with the ``small`` base: every section (memory, per-scene ratios, both
builds, bytes, read rate, codecs) runs once."""

from __future__ import annotations

import json

from online_testing import SMALLEST

from model.variant import V50_60
from pipeline.bench.cache import CODECS


def test_bench_cache_writes_json(tmp_path, small_shards, tempens):
    out = tmp_path / "cache.json"
    done = tempens("bench-cache", "--shards", small_shards, "--size", "small", "--variants",
                   "50_60", "--scenarios-per-part", "1", "--dense-agents", "12",
                   "--dense-polygons", "10", "--read-seconds", "0.1", "--agg-rate", "100",
                   "--work", tmp_path / "work", "--out", out)
    report = json.loads(out.read_text())
    assert set(report) == {"shards", "split", "size", "agents", "threads", "variants",
                           "memory", "scenes"}
    scenes = {f"fixture_{SMALLEST[:8]}", "dense_12x10"}
    # Memory: one fresh worker process per scene, the budget's batching.
    assert set(report["memory"]) == scenes
    for scene in report["memory"].values():
        [batching] = [v for k, v in scene.items() if k.startswith("budget_")]
        assert batching["peak_rss_gib"] > 0 and sum(batching["batches"]) == V50_60.num_frames
    for scene in report["scenes"].values():
        assert scene["windows"] == 2 * V50_60.num_frames  # two repeats of the M windows
        assert scene["shared_over_plain"] == scene["shared_s"] / scene["plain_s"] > 0
    entry = report["variants"]["50_60"]
    build = entry["build"]
    assert build["num_scenes"] == 1 and build["num_samples"] > 0
    assert entry["shared_over_plain"] == build["build_over_plain"] > 0
    assert entry["plain_build_over_plain"] == entry["build_plain"]["build_over_plain"] > 0
    assert entry["bytes"]["per_sample"] > 0 and entry["bytes"]["projected_train_bytes"] > 0
    read = entry["read"]
    assert read["epochs"] >= 1 and read["samples"] == read["epochs"] * build["num_samples"]
    assert read["ratio_to_agg"] == read["samples_per_s"] / 100
    assert set(entry["codecs"]["codecs"]) == set(CODECS)
    assert entry["codecs"]["codecs"]["none"]["ratio"] >= 1  # uncompressed: raw + overhead
    assert all(c["us_per_sample"] > 0 for c in entry["codecs"]["chunk_samples"].values())
    assert done.stdout.rstrip().endswith(f"bench-cache -> {out}")

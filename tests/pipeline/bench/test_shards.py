"""``tempens bench-shards`` end to end through the console script: one pass over the
fixtures, a small shard task, one small memory run."""

from __future__ import annotations

import json

import pytest


def test_bench_shards_writes_json(tmp_path, fixtures_dir, tempens):
    out = tmp_path / "shards.json"
    done = tempens("bench-shards", "--fixtures", fixtures_dir, "--out", out, "--repeat", "1",
                   "--av2-repeat", "1", "--reader-repeat", "1", "--pipeline-copies", "8",
                   "--pipeline-passes", "2", "--memory-sizes", "6", "--batch-size", "4",
                   timeout=600)
    result = json.loads(out.read_text())
    assert set(result) == {"machine", "method", "fresh_process_s", "per_fixture", "average",
                           "disk", "pipeline", "memory", "targets", "projection",
                           "page_checksum"}
    # The page CRCs' cost, measured against the same tables written and read without them.
    assert result["page_checksum"]["write_over_unchecked"] > 0
    assert result["page_checksum"]["read_over_unchecked"] > 0
    assert set(result["machine"]) == {"platform", "python", "cpu_count", "pinned_core",
                                      "load_average"}
    assert len(result["per_fixture"]) == 4
    for f in result["per_fixture"].values():
        # The timed stage is what `tempens shards` does; cutting windows is reported beside it.
        assert f["ours_ms"] == pytest.approx(f["load_ms"] + f["check_ms"] + f["encode_ms"],
                                             abs=2e-3)
        assert f["ours_with_windows_ms"] == pytest.approx(f["ours_ms"] + f["windows_ms"],
                                                          abs=2e-3)
        assert 0 < f["ours_min_ms"] <= f["ours_ms"] + 2e-3  # one pass: the min is the median
        assert 0 < f["encoded_bytes"] < f["raw_bytes"]
    assert result["disk"]["maps_stored"] == 2  # the three pit fixtures share one map
    assert set(result["disk"]["reader"]) == {f"{v}_{order}_ms" for v in ("50_60", "40_70")
                                             for order in ("sequential", "shuffled")}
    # The whole shard task, timed apart: 8 fixture replicas, two fresh shards.
    assert result["pipeline"]["scenarios"] == 8 and len(result["pipeline"]["passes_ms"]) == 2
    assert result["pipeline"]["ms_per_scenario"] > 0
    assert set(result["targets"]) >= {"ms_met", "ms_met_pipeline", "bytes_met", "memory_flat"}
    # The memory run: `tempens shards` in a one-worker cluster on 6 replicas, 2 shards.
    [memory] = result["memory"]["runs"]
    assert memory["scenarios"] == 6 and memory["shards"] == 2
    assert memory["worker_peak_rss_mb"] >= memory["worker_rss_after_mb"] > 0
    assert result["fresh_process_s"] > 0
    assert "bench-shards:" in done.stdout and done.stdout.rstrip().endswith(f"-> {out}")

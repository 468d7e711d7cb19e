"""``tempens bench-shards`` end to end through the console script: one pass over the
fixtures, a small shard task, one small memory run."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest


def test_bench_shards_writes_json(tmp_path, fixtures_dir):
    out = tmp_path / "shards.json"
    done = subprocess.run(
        [str(Path(sys.executable).with_name("tempens")), "bench-shards", "--fixtures",
         str(fixtures_dir), "--out", str(out), "--repeat", "1", "--av2-repeat", "1",
         "--reader-repeat", "1", "--pipeline-copies", "8", "--pipeline-passes", "2",
         "--memory-sizes", "6", "--batch-size", "4"],
        capture_output=True, text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr[-3000:]
    result = json.loads(out.read_text())
    assert len(result["per_fixture"]) == 4
    for f in result["per_fixture"].values():
        # The timed stage is what `tempens shards` does; cutting windows is reported beside it.
        assert f["ours_ms"] == pytest.approx(f["load_ms"] + f["check_ms"] + f["encode_ms"],
                                             abs=2e-3)
        assert f["ours_with_windows_ms"] == pytest.approx(f["ours_ms"] + f["windows_ms"],
                                                          abs=2e-3)
        assert 0 < f["encoded_bytes"] < f["raw_bytes"]
    assert result["disk"]["maps_stored"] == 2  # the three pit fixtures share one map
    # The whole shard task, timed apart: 8 fixture replicas, two fresh shards.
    assert result["pipeline"]["scenarios"] == 8 and len(result["pipeline"]["passes_ms"]) == 2
    assert result["pipeline"]["ms_per_scenario"] > 0
    assert set(result["targets"]) >= {"ms_met", "ms_met_pipeline", "bytes_met", "memory_flat"}
    # The memory run: `tempens shards` in a one-worker cluster on 6 replicas, 2 shards.
    [memory] = result["memory"]["runs"]
    assert memory["scenarios"] == 6 and memory["shards"] == 2
    assert memory["worker_peak_rss_mb"] > 0
    assert "bench-shards:" in done.stdout

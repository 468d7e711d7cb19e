"""``tempens bench-shards`` smoke test: one pass over the fixtures, a small shard task, no
memory runs."""

from __future__ import annotations

import argparse
import json

import pytest

from pipeline.shards import bench


def test_bench_shards_writes_json(tmp_path, fixtures_dir, capsys):
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    out = tmp_path / "shards.json"
    args = parser.parse_args(["--fixtures", str(fixtures_dir), "--out", str(out),
                              "--repeat", "1", "--av2-repeat", "1", "--reader-repeat", "1",
                              "--pipeline-copies", "8", "--pipeline-passes", "2",
                              "--memory-sizes"])
    assert bench.run(args) == 0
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
    assert "bench-shards:" in capsys.readouterr().out

"""``tempens bench-model`` smoke test: one scenario, one setting."""

from __future__ import annotations

import argparse
import json

from qcnet_testing import AUSTIN

from pipeline.train import bench


def test_bench_writes_json(tmp_path, parity_dir, capsys):
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    out = tmp_path / "model.json"
    args = parser.parse_args([
        "--fixtures", str(parity_dir), "--out", str(out), "--scenarios", AUSTIN,
        "--threads", "1", "--modes", "eval", "--repeats", "1", "--warmup", "0",
        "--size", "small", "--memory-epochs", "2",
    ])
    assert bench.run(args) == 0
    report = json.loads(out.read_text())
    (result,) = report["results"]
    assert result["mode"] == "eval" and result["threads"] == 1 and result["agents"] == 38
    assert result["median_s"] > 0 and result["peak_rss_mib"] > 0
    assert "speedup_vs_reference" not in report["summary"]  # needs the 2-thread setting
    memory = report["summary"]["training_memory"]
    assert len(memory["rss_mib_per_epoch"]) == 2 and min(memory["rss_mib_per_epoch"]) > 0
    assert memory["growth_after_first_epoch_mib"] == (
        memory["rss_mib_per_epoch"][1] - memory["rss_mib_per_epoch"][0])
    assert "slope_after_first_epoch_mib_per_epoch" in memory
    assert "bench-model" in capsys.readouterr().out

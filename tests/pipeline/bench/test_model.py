"""``tempens bench-model`` end to end through the console script: one scenario, both modes
at one thread, each in its own fresh process, and a short memory-growth run."""

from __future__ import annotations

import json

import pytest
from qcnet_testing import AUSTIN

from model.errors import InputError
from pipeline.cli import main


def test_bench_model_writes_json(tmp_path, parity_dir, tempens):
    out = tmp_path / "model.json"
    done = tempens("bench-model", "--fixtures", parity_dir, "--out", out, "--scenarios", AUSTIN,
                   "--threads", "1", "--modes", "eval", "train", "--repeats", "2", "--warmup",
                   "0", "--size", "small", "--memory-epochs", "2")
    report = json.loads(out.read_text())
    assert set(report) == {"machine", "summary", "results"}
    assert set(report["machine"]) == {"platform", "processor", "torch", "cpu_count"}
    assert [(r["mode"], r["threads"]) for r in report["results"]] == [("eval", 1), ("train", 1)]
    for result in report["results"]:
        assert result["agents"] == 38 and result["device"] == "cpu"
        assert len(result["times_s"]) == 2 and min(result["times_s"]) == result["min_s"] > 0
        assert result["min_s"] <= result["median_s"] <= max(result["times_s"])
        assert result["peak_rss_mib"] > 0 and result["peak_gpu_mib"] is None
    assert "speedup_vs_reference" not in report["summary"]  # needs the 2-thread setting
    memory = report["summary"]["training_memory"]
    assert len(memory["rss_mib_per_epoch"]) == 2 and min(memory["rss_mib_per_epoch"]) > 0
    assert len(memory["epoch_s"]) == 2 and min(memory["epoch_s"]) > 0
    assert memory["growth_after_first_epoch_mib"] == (
        memory["rss_mib_per_epoch"][1] - memory["rss_mib_per_epoch"][0])
    assert "slope_after_first_epoch_mib_per_epoch" in memory
    assert done.stdout.rstrip().endswith(f"bench-model -> {out}")


@pytest.mark.parametrize(("option", "value"), [("--repeats", "0"), ("--warmup", "-1"),
                                               ("--memory-epochs", "-1")])
def test_bench_model_refuses_a_loop_that_times_nothing(tmp_path, option, value):
    """Refused before any process starts or any file is written."""
    out = tmp_path / "model.json"
    with pytest.raises(InputError, match=f"{option} must be >= "):
        main(["bench-model", "--out", str(out), option, value])
    assert not out.exists()

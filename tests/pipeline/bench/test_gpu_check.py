"""``tempens gpu-check`` through the console script: its whole path on the CPU at tiny sizes
(what a machine without a GPU can check), and the refusal when CUDA is asked for and absent."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from shared_fixtures import require

from pipeline.cli import main


def test_tiny_cpu_run_measures_every_part(tmp_path: Path, tempens) -> None:
    require("av2-fixtures")
    require("qcnet-parity")
    out = tmp_path / "gpu-check.json"
    done = tempens("gpu-check", "--device", "cpu", "--tiny", "--out", out)
    report = json.loads(out.read_text())
    printed = done.stdout
    assert json.loads(printed[printed.rindex('{\n "device"'):]) == report  # the JSON, last
    assert report["device"] == "cpu" and report["card"] is None and report["tiny"]
    assert report["wall_s"] > 0
    model = report["bench_model"]
    for part in ("eval_forward", "train_step"):
        assert model[part]["median_ms"] > 0 and model[part]["peak_gpu_mib"] is None
        assert model[part]["seconds"] >= model[part]["median_ms"] / 1e3  # warm-up included
    cache = report["cache_queries"]
    assert cache["cpu"]["windows"] == cache["device"]["windows"] > 0
    assert cache["device"]["windows_per_s"] > 0 and cache["device"]["peak_gpu_mib"] is None
    # Both caches ran on the CPU: the same floats, whatever the path's rounding.
    assert cache["max_abs_diff_vs_cpu"]["mode_queries"] == 0.0 and cache["agrees"]
    epoch = report["train_agg_epoch"]
    assert epoch["samples"] == cache["device"]["samples"] > 0
    assert epoch["peak_gpu_mib"] is None
    online = report["bench_online"]
    assert online["agents"] == 20 and online["paper_ms"] == {"single": 80.0, "te": 108.0,
                                                             "card": "RTX 4090"}
    for setting in ("single_full", "te_full", "te_incremental"):
        assert online[f"{setting}_ms"] > 0
    assert set(report["goals"]) == {"te_incremental_within_single", "single_within_80ms",
                                    "caches_agree_1e-3", "shared_cache_within_half_of_plain"}
    assert cache["device_plain"]["windows"] == cache["device"]["windows"]
    assert cache["shared_over_plain_build"] > 0


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is present")
def test_cuda_without_a_gpu_says_so(tmp_path: Path, capsys) -> None:
    """In process: the console script's run above covers the entry point, and a second
    interpreter importing every stage costs seconds on the shared cores."""
    out = tmp_path / "gpu-check.json"
    assert main(["gpu-check", "--out", str(out)]) == 1
    assert "no GPU present" in capsys.readouterr().err
    assert not out.exists()

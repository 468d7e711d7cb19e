"""``tempens bench-online`` on tiny settings, through the console script: the report's keys
and sane values (no timing); and ``compare`` on a receptive field wider than the window."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from av2_testing import tiny_base_config
from online_testing import SMALLEST

from model.aggregation.checkpoint import init_from_base
from model.aggregation.decoder import AggregationDecoder
from model.errors import InputError
from model.online.predictor import OnlinePredictor
from model.qcnet.network import QCNet
from model.variant import Variant
from pipeline.bench.online import SETTINGS, compare, run_streams
from pipeline.cli import main
from pipeline.online.scenes import record_frames
from pipeline.shards.scenario import ScenarioRecord


def test_bench_online_report(tmp_path: Path, fixtures_dir: Path, tempens) -> None:
    out = tmp_path / "online.json"
    done = tempens("bench-online", "--size", "small", "--frames", "2", "--warmup", "0",
                   "--threads", "1", "--dense-agents", "12", "--dense-polygons", "10",
                   "--scenarios", fixtures_dir / SMALLEST, "--out", out)
    report = json.loads(out.read_text())
    assert set(report) == {"variant", "size", "weights", "threads", "device", "frames",
                           "warmup", "first_predicted_step", "machine", "load_average_start",
                           "load_average_end", "paper", "receptive_field_steps", "scenes",
                           "incremental_vs_full"}
    assert report["paper"] == {"single_ms": 80.0, "te_ms": 108.0, "ratio": 1.35}
    assert set(report["scenes"]) == {"dense_12x10", SMALLEST}
    for row in report["scenes"].values():
        for setting, _, _ in SETTINGS:
            assert 0 < row[f"{setting}_median_ms"] <= row[f"{setting}_p90_ms"]
        assert row["ratio_te_full"] > 0 and row["ratio_te_incremental"] > 0
        assert row["paper_ratio"] == 1.35 and row["agents_max"] > 0
    comparison = report["incremental_vs_full"]
    # The small configuration's receptive field lies inside the window: the two agree.
    assert report["receptive_field_steps"] < 50
    for name, scene in comparison.items():
        for kind in ("ensemble", "single"):
            entry = scene[kind]
            assert entry["later_frames"] == 1
            assert entry["first_window_max_displacement_m"] < 1e-4
            assert 0 <= entry["displacement_max_m"] < 1e-4
            if name == SMALLEST:
                assert entry["samples"] > 0 and entry["minFDE_full"] > 0
                assert entry["minADE_diff"]["max_abs"] < 1e-4
    assert done.stdout.rstrip().endswith(f"bench-online -> {out}")


@pytest.mark.parametrize(("argv", "message"), [
    (["--frames", "0"], "--frames must be >= 1, got 0"),
    (["--warmup", "-1"], "--warmup must be >= 0, got -1")])
def test_bench_online_refuses_nothing_to_time(tmp_path: Path, argv, message) -> None:
    with pytest.raises(InputError, match=message):
        main(["bench-online", *argv, "--out", str(tmp_path / "online.json")])


def test_first_step_rule_effect_is_measured(record: ScenarioRecord, variant: Variant) -> None:
    """A receptive field spanning the window (3 + 48 > 50 steps): incremental and full
    recomputation agree at the first full window only; ``compare`` measures the change."""
    cfg = dataclasses.replace(tiny_base_config(variant), num_t2m_steps=48)
    torch.manual_seed(5)
    base = QCNet(cfg).eval()
    agg = AggregationDecoder(cfg, "add", variant.horizon_slice(variant.latest_step))
    init_from_base(agg, base.decoder.state_dict())
    agg.eval()
    first = cfg.num_historical_steps - 1
    frames = list(record_frames(record, last=first + 3))
    predictors = {e: OnlinePredictor(base, agg, variant.num_frames, e)
                  for e in ("incremental", "full")}
    for predictor in predictors.values():
        predictor.set_map(record.map_features)
    preds = run_streams(predictors, frames, first, warmup=0)[1]
    result = compare(preds["incremental"], preds["full"], first, agg.horizon, record)
    for kind in ("ensemble", "single"):
        entry = result[kind]
        assert entry["first_window_max_displacement_m"] < 1e-4
        assert entry["later_frames"] == 3 and entry["displacement_max_m"] > 1e-4
        assert entry["samples"] > 0
        assert entry["minFDE_diff"]["max_abs"] > 0

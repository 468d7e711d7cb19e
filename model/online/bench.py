"""``bench-online``: per-frame latency of single-frame vs temporally ensembled prediction.

Three settings per scene, each after warm-up frames: the single-frame base with full
recomputation, temporal ensembling with full recomputation, and temporal ensembling with
incremental encoding. Scenes: one built to the paper's densest counts (190 agents, 169
polygons) and the real AV2 fixtures. The paper's Table 5 ratio (TE / single) is 1.35.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch

from model.aggregation.checkpoint import init_from_base
from model.aggregation.decoder import AggregationDecoder
from model.config import QCNetConfig
from model.online.predictor import Frame, OnlinePredictor
from model.online.scenes import record_frames, synthetic_drive, synthetic_map
from model.qcnet import QCNet
from pipeline.config import get_variant
from pipeline.shards.scenario import load_scenario

PAPER_RATIO = 1.35
FIXTURES = Path(__file__).resolve().parents[2].parent / "shared" / "av2-fixtures" / "val"
SETTINGS = (("single_full", False, "full"), ("te_full", True, "full"),
            ("te_incremental", True, "incremental"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--variant", default="50_60")
    parser.add_argument("--config", default="full", choices=("full", "small"))
    parser.add_argument("--frames", type=int, default=8, help="timed frames per setting")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("data/bench/online.json"))


def _time(predictor: OnlinePredictor, frames: Iterable[Frame], start: int, warmup: int
          ) -> list[float]:
    """Feed every frame; time those from ``start + warmup`` on -> seconds per frame."""
    times = []
    for frame in frames:
        t0 = time.perf_counter()
        predictor.step(frame)
        if frame.step >= start + warmup:
            times.append(time.perf_counter() - t0)
    return times


@torch.no_grad()
def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    variant = get_variant(args.variant)
    torch.manual_seed(0)
    base = QCNet(QCNetConfig.for_variant(variant, args.config)).eval()
    agg = AggregationDecoder(base.config, "add", variant.horizon_slice(variant.latest_step))
    init_from_base(agg, base.decoder.state_dict())
    agg.eval()
    t = variant.num_historical_steps
    last = t - 1 + args.warmup + args.frames
    scenes: dict[str, tuple[dict, list[Frame]]] = {}
    rng = np.random.default_rng(0)
    scenes["dense_190x169"] = (synthetic_map(rng, 169),
                               list(synthetic_drive(rng, 190, last + 1)))
    for path in sorted(FIXTURES.glob("*")) if FIXTURES.is_dir() else []:
        record = load_scenario(path)
        scenes[path.name] = (record.map_features, list(record_frames(record, last=last)))
    report: dict[str, dict] = {}
    for name, (map_features, frames) in scenes.items():
        row: dict[str, float] = {}
        for setting, ensemble, encoding in SETTINGS:
            predictor = OnlinePredictor(base, agg if ensemble else None, variant.num_frames,
                                        encoding)
            predictor.set_map(map_features)
            # Frames before the first full window only fill the buffers (untimed).
            times = _time(predictor, frames, t - 1, args.warmup)
            row[f"{setting}_median_ms"] = 1e3 * float(np.median(times))
            row[f"{setting}_p90_ms"] = 1e3 * float(np.percentile(times, 90))
        single = row["single_full_median_ms"]
        row["ratio_te_full"] = row["te_full_median_ms"] / single
        row["ratio_te_incremental"] = row["te_incremental_median_ms"] / single
        row["agents_last_frame"] = len(frames[-1].track_id)
        report[name] = row
        print(f"{name}: single {single:.0f} ms, TE full {row['te_full_median_ms']:.0f} ms "
              f"(x{row['ratio_te_full']:.2f}), TE incremental "
              f"{row['te_incremental_median_ms']:.0f} ms (x{row['ratio_te_incremental']:.2f}); "
              f"paper x{PAPER_RATIO}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"variant": variant.name, "config": args.config,
                                    "threads": args.threads, "frames": args.frames,
                                    "paper_ratio": PAPER_RATIO, "scenes": report}, indent=2))
    return 0

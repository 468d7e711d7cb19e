"""``tempens bench-agg``: aggregation training from the cache against the authors' approach.

Side by side, in one run, on the same batches (each the cache's training samples of one real
scenario: its scored and focal tracks), one training step of the aggregation decoder
(forward, loss, backward, AdamW step):

- *cached*: from a ready ``CacheBatch``, as ``train-agg`` trains;
- *on the fly*: the frozen base (encoder and decoder, eval, no grad) first runs on the M
  windows to produce the mode queries, which are laid out as the same batch; the windows
  are collated beforehand, so data preparation is charged to neither side.

One scenario per batch is the most favourable batching for the on-the-fly side (every base
forward serves all of its scene's samples); the cache's shuffled batches mix scenes. With
``--cache`` it also times one epoch of training on that query cache (reading included).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from model.aggregation.batch import CacheBatch
from model.aggregation.checkpoint import init_from_base
from model.aggregation.decoder import AGGREGATIONS, AggregationDecoder
from model.aggregation.losses import aggregation_loss
from model.qcnet.batch import to_device
from model.qcnet.config import QCNetConfig
from model.qcnet.network import QCNet
from model.variant import Variant, get_variant
from pipeline.aggregation.frames import assemble, frame_batches
from pipeline.bench.harness import (
    AV2_VAL,
    Host,
    add_out,
    check_counts,
    load_average,
    print_summary,
    timed,
    write_result,
)
from pipeline.cache.dataset import RankedCacheDataset
from pipeline.cache.reader import QueryCache
from pipeline.cache.store import cache_path
from pipeline.cache.writer import TARGET_CATEGORIES
from pipeline.options import add_device, add_variant
from pipeline.shards.scenario import load_scenario
from pipeline.train.module import parameter_groups

TARGET_SPEEDUP = 20.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_variant(parser)
    parser.add_argument("--agg", default="add", choices=AGGREGATIONS)
    parser.add_argument("--size", choices=["full", "small"], default="full",
                        help="model configuration of the step comparison (random weights)")
    parser.add_argument("--scenarios", type=Path, default=AV2_VAL,
                        help="folder of AV2 scenario folders (default: the real fixtures)")
    parser.add_argument("--agents", choices=sorted(TARGET_CATEGORIES), default="scored",
                        help="which tracks are samples (the cache's training default)")
    parser.add_argument("--repeats", type=int, default=2, help="timed passes over the batches")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch intra-op threads (default: torch's choice)")
    parser.add_argument("--cache", type=Path, default=None,
                        help="query cache root: also time one training epoch on its train split")
    parser.add_argument("--batch-size", type=int, default=32, help="batch of the epoch timing")
    add_device(parser)
    add_out(parser, "agg")


def _decoder(base: QCNet, agg: str, variant: Variant
             ) -> tuple[AggregationDecoder, torch.optim.Optimizer]:
    decoder = AggregationDecoder(base.config, agg, variant.horizon_slice(variant.latest_step))
    init_from_base(decoder, base.decoder.state_dict())
    decoder.to(next(base.parameters()).device)
    optimizer = torch.optim.AdamW(parameter_groups(decoder, 1e-4), lr=2.5e-4)
    return decoder.train(), optimizer


def train_step(decoder: AggregationDecoder, optimizer: torch.optim.Optimizer,
               batch: CacheBatch) -> float:
    """One training step of ``train-agg``; returns the loss."""
    optimizer.zero_grad(set_to_none=True)
    loss = aggregation_loss(decoder(batch), batch.gt, batch.gt_mask)["total"]
    loss.backward()
    optimizer.step()
    return loss.item()


def compare_steps(base: QCNet, frames: Sequence[list[dict]], scenario_ids: Sequence[str],
                  variant: Variant, agg: str, categories: Sequence[int], repeats: int
                  ) -> dict[str, Any]:
    """Time both sides on the same batches (one per scenario), alternating which goes first."""
    device = next(base.parameters()).device
    batches = [assemble(base, f, variant, [s], categories)
               for f, s in zip(frames, scenario_ids, strict=True)]
    cached, cached_opt = _decoder(base, agg, variant)
    fly, fly_opt = _decoder(base, agg, variant)
    rows = [{"scenario_id": s, "samples": len(b.track_id), "cached_s": 0.0, "on_the_fly_s": 0.0,
             "on_the_fly_base_s": 0.0} for s, b in zip(scenario_ids, batches, strict=True)]

    def cached_step(i: int) -> None:
        train_step(cached, cached_opt, batches[i])

    def on_the_fly_step(i: int) -> None:
        batch, seconds = timed(
            lambda: assemble(base, frames[i], variant, [scenario_ids[i]], categories),
            device=device)
        rows[i]["on_the_fly_base_s"] += seconds
        train_step(fly, fly_opt, batch)

    cached_step(0)  # warm-up: allocator, first-call paths
    on_the_fly_step(0)
    rows[0]["on_the_fly_base_s"] = 0.0
    for r in range(repeats):
        for i in range(len(batches)):
            order = [("cached_s", cached_step), ("on_the_fly_s", on_the_fly_step)]
            for key, step in order if (r + i) % 2 == 0 else order[::-1]:
                rows[i][key] += timed(lambda step=step, i=i: step(i), device=device)[1]
    samples = repeats * sum(row["samples"] for row in rows)
    out: dict[str, Any] = {"batches": rows, "timed_samples": samples}
    for key in ("cached", "on_the_fly"):
        seconds = sum(row[f"{key}_s"] for row in rows)
        out[key] = {"seconds": seconds, "samples_per_s": samples / seconds}
    out["speedup"] = out["cached"]["samples_per_s"] / out["on_the_fly"]["samples_per_s"]
    return out


def time_epoch(path: Path, variant: Variant, agg: str, batch_size: int,
               device: torch.device | str = "cpu") -> dict[str, Any]:
    """One training epoch on the query cache at ``path`` (reading included), with a decoder
    of the cache's base configuration (random weights), on ``device``."""
    config = QCNetConfig.from_hparams(QueryCache(path).attrs["base_hparams"])
    torch.manual_seed(0)
    decoder = AggregationDecoder(config, agg, variant.horizon_slice(variant.latest_step))
    decoder = decoder.to(device).train()
    optimizer = torch.optim.AdamW(parameter_groups(decoder, 1e-4), lr=2.5e-4)
    dataset = RankedCacheDataset(path, batch_size, shuffle=True)

    def epoch() -> tuple[int, int]:
        samples = batches = 0
        for batch in dataset:
            train_step(decoder, optimizer, batch.to(device))
            samples += len(batch.track_id)
            batches += 1
        return samples, batches

    (samples, batches), seconds = timed(epoch, device=device)
    return {"cache": str(path), "samples": samples, "batches": batches,
            "seconds": seconds, "samples_per_s": samples / seconds}


def run(args: argparse.Namespace) -> int:
    check_counts(args.repeats)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    variant = get_variant(args.variant)
    dirs = sorted(p for p in args.scenarios.iterdir() if p.is_dir())
    records = [load_scenario(d) for d in dirs]
    torch.manual_seed(0)
    base = QCNet(QCNetConfig.for_variant(variant, args.size)).eval().to(args.device)
    frames = [[to_device(b, args.device) for b in frame_batches([r], variant)] for r in records]
    load_before = load_average()
    steps = compare_steps(base, frames, [d.name for d in dirs], variant, args.agg,
                          TARGET_CATEGORIES[args.agents], args.repeats)
    host = Host.capture()
    result: dict[str, Any] = {
        "variant": variant.name, "agg": args.agg, "size": args.size, "agents": args.agents,
        "repeats": args.repeats, "threads": torch.get_num_threads(), "device": args.device,
        "machine": {"cpus": host.cpu_count, "processor": host.cpu,
                    "loadavg_before": load_before, "loadavg_after": load_average()},
        **steps, "target_speedup": TARGET_SPEEDUP,
        "meets_target": steps["speedup"] >= TARGET_SPEEDUP,
    }
    train_cache = None if args.cache is None else cache_path(args.cache, variant, "train")
    if train_cache is None:
        result["epoch"] = {"skipped": "no --cache given: time per epoch needs a query cache"}
    elif not train_cache.exists():
        result["epoch"] = {"skipped": f"no query cache at {train_cache} (run cache-queries)"}
    else:
        result["epoch"] = time_epoch(train_cache, variant, args.agg, args.batch_size,
                                     args.device)
    write_result(args.out, result)
    print(f"bench-agg: {variant.name}/{args.agg} {args.size}, {torch.get_num_threads()} threads, "
          f"{steps['timed_samples']} samples: cached {steps['cached']['samples_per_s']:.1f} "
          f"samples/s, on the fly {steps['on_the_fly']['samples_per_s']:.2f} samples/s -> "
          f"{steps['speedup']:.1f}x (target {TARGET_SPEEDUP:.0f}x)")
    epoch = result["epoch"]
    if "skipped" in epoch:
        print(f"bench-agg: epoch time skipped ({epoch['skipped']})")
    else:
        print(f"bench-agg: one epoch on {epoch['cache']}: {epoch['samples']} samples in "
              f"{epoch['seconds']:.1f} s ({epoch['samples_per_s']:.1f} samples/s)")
    print_summary("bench-agg", args.out)
    return 0

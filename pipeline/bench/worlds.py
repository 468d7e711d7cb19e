"""``tempens bench-worlds``: what a denser world costs the base's training, side by side.

The base recipe's training step (QCNet, a batch of train windows drawn from each shard root
in turn, forward, loss, backward, AdamW) is timed on two or more worlds' shards, the worlds
interleaved step by step so that the machine's load falls on each alike. It reports each
world's median step, its agents and map polygons per batch, and its ratio to the first
world's: the figure a study on a denser world budgets its base with (issue 43).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.errors import InputError
from model.variant import get_variant
from pipeline import options
from pipeline.bench.harness import Host, add_out, check_counts, print_summary, write_result


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shards", type=Path, nargs="+", required=True,
                        help="shard roots (each with train/), the first the reference")
    parser.add_argument("--names", nargs="+", default=None,
                        help="a name per shard root (default: the roots' folder names)")
    options.add_variant(parser)
    parser.add_argument("--size", choices=["full", "small"], default="small")
    parser.add_argument("--batch-size", type=int, default=4, help="windows per step")
    parser.add_argument("--repeats", type=int, default=10, help="timed steps per world")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    add_out(parser, "worlds")


def step_times(shards: list[Path], variant: str, size: str, batch_size: int, repeats: int,
               warmup: int, seed: int) -> list[dict[str, Any]]:
    """Per world: median and each timed step (s), agents and polygons per batch."""
    from model.qcnet.config import QCNetConfig
    from model.qcnet.losses import qcnet_loss
    from model.qcnet.network import QCNet
    from pipeline.train.data import WindowDataset, collate_windows, training_frames

    v = get_variant(variant)
    sets = [WindowDataset(root, "train", v, training_frames(v)) for root in shards]
    torch.manual_seed(seed)
    model = QCNet(QCNetConfig.for_variant(v, size=size)).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-4)
    rng = np.random.default_rng(seed)
    found = [{"seconds": [], "agents": [], "polygons": []} for _ in sets]
    for step in range(warmup + repeats):
        for world, windows in zip(found, sets, strict=True):
            picks = rng.choice(len(windows), min(batch_size, len(windows)), replace=False)
            batch = collate_windows([windows[int(i)] for i in picks])
            t0 = time.perf_counter()
            optimizer.zero_grad(set_to_none=True)
            qcnet_loss(model(batch), batch, model.config)["total"].backward()
            optimizer.step()
            if step >= warmup:
                world["seconds"].append(time.perf_counter() - t0)
                world["agents"].append(int(batch["agent__position"].shape[0]))
                world["polygons"].append(int(batch["map_polygon__position"].shape[0]))
    return [{"median_s": statistics.median(w["seconds"]), "seconds": w["seconds"],
             "agents_per_batch": float(np.mean(w["agents"])),
             "polygons_per_batch": float(np.mean(w["polygons"]))} for w in found]


def run(args: argparse.Namespace) -> int:
    check_counts(args.repeats, args.warmup)
    names = args.names or [root.name for root in args.shards]
    if len(names) != len(args.shards):
        raise InputError(f"--names: {len(names)} names for {len(args.shards)} shard roots")
    for root in args.shards:
        if not (root / "train" / "manifest.json").is_file():
            raise InputError(f"{root}: no train/manifest.json (run `tempens shards` first)")
    torch.set_num_threads(args.threads)
    worlds = step_times(args.shards, args.variant, args.size, args.batch_size, args.repeats,
                        args.warmup, args.seed)
    first = worlds[0]["median_s"]
    for name, root, world in zip(names, args.shards, worlds, strict=True):
        world.update(name=name, shards=str(root), ratio_to_first=world["median_s"] / first)
    host = Host.capture()
    report = {"machine": {"platform": host.platform, "processor": host.processor,
                          "torch": host.torch, "threads": args.threads},
              "setting": {"variant": args.variant, "size": args.size,
                          "batch_size": args.batch_size, "repeats": args.repeats,
                          "warmup": args.warmup, "seed": args.seed},
              "worlds": worlds}
    write_result(args.out, report)
    for world in worlds:
        print(f"{world['name']:>12}: {world['median_s']:.2f} s a step, "
              f"{world['agents_per_batch']:.0f} agents and {world['polygons_per_batch']:.0f} "
              f"polygons a batch, x{world['ratio_to_first']:.2f}")
    print_summary("bench-worlds", args.out, " ".join(
        f"{w['name']} x{w['ratio_to_first']:.2f}" for w in worlds[1:]))
    return 0

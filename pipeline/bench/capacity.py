"""``tempens capacity``: what the full AV2 costs, projected from measured benchmark JSONs.

Every figure is read from a benchmark's JSON (the command that wrote it is named beside it)
and scaled to AV2's split sizes (``AV2_SPLIT_SCENARIOS``); nothing is estimated here. The
GPU row needs a ``gpu-check`` JSON: without one it says "not measured".

The authors' way is the comparison: their training step runs the whole base (encoder and
decoder) on the 10 frames of every sample, in every epoch (``training_step``'s
``for time_shift in range(1, 11)`` in TempEnSLearnAgg-QCNet), over a cosine schedule of 8
epochs (``T_max = 8``; their ``train.py`` defaults to ``max_epochs=64``).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from model.errors import InputError
from model.variant import get_variant
from pipeline.bench.gpu_check import VARIANT
from pipeline.bench.harness import AV2_SPLIT_SCENARIOS

#: Base passes per training sample in the authors' training: 10 frames x 8 epochs.
AUTHORS_FRAMES, AUTHORS_EPOCHS = 10, 8
HOURS_PER_DAY = 24


def read_bench(path: Path, what: str) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: no {what} JSON (run it first)") from None
    except json.JSONDecodeError as err:
        raise InputError(f"{path}: not a {what} JSON ({err})") from None


def cache_figures(bench: dict[str, Any], path: Path) -> dict[str, float]:
    """Per-scenario figures of a ``bench-cache`` JSON's timed variant."""
    try:
        variant = next(v for v in bench["variants"].values() if "build" in v)
        build, sizes = variant["build"], variant["bytes"]
        scenes = build["num_scenes"]
        return {
            "agents": bench["agents"], "size": bench["size"], "threads": bench["threads"],
            "targets_per_scenario": sizes["targets_per_scenario"],
            "bytes_per_sample": sizes["per_sample"],
            "bytes_per_scene": sizes["per_scene"],
            # CPU time where the bench measured it (its wall time grows with the load).
            "cpu_s_per_scenario": build.get("cache_cpu_s", build["cache_s"]) / scenes,
            "plain_s_per_scenario": build.get("plain_cpu_s", build["plain_s"]) / scenes,
            "clock": "thread CPU" if "cache_cpu_s" in build else "wall",
            "shared_over_plain": variant["shared_over_plain"],
        }
    except (KeyError, StopIteration, ZeroDivisionError) as err:
        raise InputError(f"{path}: not a bench-cache JSON with a timed build ({err})") from None


def shard_figures(bench: dict[str, Any], path: Path) -> dict[str, float]:
    """Per-scenario figures of a ``bench-shards`` JSON."""
    try:
        return {"bytes_per_scenario": bench["disk"]["bytes_per_scenario"],
                "cpu_s_per_scenario": bench["pipeline"]["ms_per_scenario"] / 1e3}
    except KeyError as err:
        raise InputError(f"{path}: not a bench-shards JSON ({err})") from None


def gpu_seconds_per_scenario(bench: dict[str, Any], path: Path) -> float:
    """The device cache build's seconds per scenario of a ``gpu-check`` JSON."""
    try:
        build = bench["cache_queries"]["device"]
        return build["seconds"] / (build["windows"] / get_variant(VARIANT).num_frames)
    except (KeyError, ZeroDivisionError) as err:
        raise InputError(f"{path}: not a gpu-check JSON with a cache build ({err})") from None


def plan(shards: dict, scored: dict, focal: dict | None, gpu_s: float | None) -> list[dict]:
    """The capacity rows: what, per scenario, for the full AV2, and how it was measured."""
    total = sum(AV2_SPLIT_SCENARIOS.values())
    train = AV2_SPLIT_SCENARIOS["train"]
    rows = [{"what": "shard bytes", "per_scenario": f"{shards['bytes_per_scenario'] / 1e3:.0f} kB",
             "av2": f"{shards['bytes_per_scenario'] * total / 1e9:.1f} GB", "by": "shards"}]
    # Without a focal bench, its bytes are the scored bench's sample and scene (neither
    # depends on how many targets a scenario has) at one target a scenario.
    focal_bytes, focal_by = ((focal, "cache-focal") if focal else
                             ({**scored, "targets_per_scenario": 1.0}, "cache-scored"))
    for name, fig, by in (("focal", focal_bytes, focal_by), ("scored", scored, "cache-scored")):
        targets = fig["targets_per_scenario"]
        per = targets * fig["bytes_per_sample"] + fig["bytes_per_scene"]
        rows.append({"what": f"cache bytes, {name} agents ({targets:.1f} per scenario; "
                             f"{fig['bytes_per_sample'] / 1e3:.1f} kB per sample, "
                             f"{fig['bytes_per_scene'] / 1e3:.1f} kB per scene)",
                     "per_scenario": f"{per / 1e6:.2f} MB", "av2": f"{per * total / 1e9:.0f} GB",
                     "by": by})
    cpu_h = shards["cpu_s_per_scenario"] * total / 3600
    rows.append({"what": "shards, CPU", "per_scenario": f"{shards['cpu_s_per_scenario']:.3f} s",
                 "av2": f"{cpu_h:.1f} CPU-hours", "by": "shards"})
    for name, fig in (("focal", focal), ("scored", scored)):
        if fig is None:
            continue
        hours = fig["cpu_s_per_scenario"] * total / 3600
        workers = math.ceil(hours / HOURS_PER_DAY)
        rows.append({"what": f"cache, `{fig['size']}` base on CPU ({fig['threads']} thread, "
                             f"{fig['clock']} seconds), {name} agents",
                     "per_scenario": f"{fig['cpu_s_per_scenario']:.2f} s",
                     "av2": f"{hours:.0f} CPU-hours: {workers} one-thread workers for a day",
                     "by": f"cache-{name}"})
    rows.append({"what": "cache on a GPU", "per_scenario": "not measured" if gpu_s is None
                 else f"{gpu_s:.3f} s", "av2": "not measured" if gpu_s is None
                 else f"{gpu_s * total / 3600:.1f} GPU-hours", "by": "gpu-check"})
    passes = AUTHORS_FRAMES * AUTHORS_EPOCHS
    ours = AUTHORS_FRAMES * scored["shared_over_plain"]
    authors_h = passes * scored["plain_s_per_scenario"] / AUTHORS_FRAMES * train / 3600
    rows.append({"what": "base compute per training scenario: the authors' training "
                         f"({AUTHORS_FRAMES} frames x {AUTHORS_EPOCHS} epochs of full passes) "
                         "against one shared cache build",
                 "per_scenario": f"{passes} against {ours:.1f} plain-pass equivalents "
                                 f"({passes / ours:.0f}x)",
                 "av2": f"train: {authors_h:.0f} against "
                        f"{scored['cpu_s_per_scenario'] * train / 3600:.0f} CPU-hours",
                 "by": "cache-scored"})
    return rows


def markdown(rows: list[dict], sources: dict[str, str]) -> str:
    total = sum(AV2_SPLIT_SCENARIOS.values())
    split_text = ", ".join(f"{n:,} {s}" for s, n in AV2_SPLIT_SCENARIOS.items())
    lines = [f"| what | per scenario | full AV2 ({total:,} scenarios: {split_text}) "
             "| measured by |", "|---|---|---|---|"]
    for row in rows:
        lines.append(f"| {row['what']} | {row['per_scenario']} | {row['av2']} | "
                     f"{sources.get(row['by'], 'not measured')} |")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shards-bench", type=Path, required=True,
                        help="a bench-shards JSON (shard bytes and CPU seconds per scenario)")
    parser.add_argument("--cache-bench", type=Path, required=True,
                        help="a bench-cache JSON with --agents scored")
    parser.add_argument("--cache-bench-focal", type=Path, default=None,
                        help="a bench-cache JSON with --agents focal")
    parser.add_argument("--gpu-check", type=Path, default=None,
                        help="a gpu-check JSON (without one the GPU row is not measured)")


def capacity_table(shards_bench: Path, cache_bench: Path, cache_bench_focal: Path | None = None,
                   gpu_check: Path | None = None) -> str:
    """The markdown capacity table of these benchmark JSONs (their paths named in it)."""
    shards = shard_figures(read_bench(shards_bench, "bench-shards"), shards_bench)
    scored = cache_figures(read_bench(cache_bench, "bench-cache"), cache_bench)
    focal = (cache_figures(read_bench(cache_bench_focal, "bench-cache"), cache_bench_focal)
             if cache_bench_focal else None)
    gpu = (gpu_seconds_per_scenario(read_bench(gpu_check, "gpu-check"), gpu_check)
           if gpu_check else None)
    sources = {"shards": f"`{shards_bench}`", "cache-scored": f"`{cache_bench}`"}
    if cache_bench_focal:
        sources["cache-focal"] = f"`{cache_bench_focal}`"
    if gpu_check:
        sources["gpu-check"] = f"`{gpu_check}`"
    return markdown(plan(shards, scored, focal, gpu), sources)


def run(args: argparse.Namespace) -> int:
    print(capacity_table(args.shards_bench, args.cache_bench, args.cache_bench_focal,
                         args.gpu_check))
    return 0

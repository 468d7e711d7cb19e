"""``tempens bench-shards``: per-scenario cost of shard preprocessing on one core.

Per scenario: ``load_scenario`` + ``encode_record`` + every window of both variants (10 frames
each), and separately the training reader's path (``decode_record`` + the same windows);
against av2's own loaders (``load_argoverse_scenario_parquet`` + ``ArgoverseStaticMap.
from_json``) timed in the same run. Also bytes per scenario (encoded) against the raw files,
and the wall time projected for the whole AV2 dataset. The scenarios are the four real
fixtures, each processed ``--repeat`` times round-robin. Times are this thread's CPU time
(wall time counts the waits when other processes share the core); per-fixture times are
medians (``ours_min_ms``: sums of the per-stage minima, what an unshared core gives), the
summary averages them over fixtures.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

from av2.datasets.motion_forecasting.scenario_serialization import (
    load_argoverse_scenario_parquet,
)
from av2.map.map_api import ArgoverseStaticMap

from pipeline.config import V40_70, V50_60
from pipeline.shards.codec import decode_record, encode_record
from pipeline.shards.scenario import ScenarioRecord, load_scenario, scenario_paths
from pipeline.shards.windows import cut_window

DEFAULT_FIXTURES = Path(__file__).resolve().parents[2] / ".." / "shared" / "av2-fixtures" / "val"
AV2_SCENARIOS = 250_000  # train + val + test of the AV2 motion-forecasting dataset
TARGET_MS = 4.0
TARGET_BYTES = 60_000
_VARIANTS = (V50_60, V40_70)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--fixtures", type=Path, default=DEFAULT_FIXTURES,
                        help="folder of AV2 scenario folders (default: the shared fixtures)")
    parser.add_argument("--repeat", type=int, default=30,
                        help="passes over the scenarios for our pipeline")
    parser.add_argument("--av2-repeat", type=int, default=5,
                        help="passes over the scenarios for av2's loaders")
    parser.add_argument("--cores", type=int, default=16, help="cores of the projected run")
    parser.add_argument("--out", type=Path, default=Path("data/bench/shards.json"))


def _windows(record: ScenarioRecord) -> None:
    for variant in _VARIANTS:
        for step in variant.frame_steps:
            cut_window(record, variant.num_historical_steps, variant.num_future_steps, step)


def _timed(fn: Callable[[], object]) -> tuple[float, object]:
    """CPU seconds of this thread spent in ``fn``: unlike wall time, not inflated by other
    processes sharing the core (the benchmark machine is shared)."""
    start = time.thread_time()
    out = fn()
    return time.thread_time() - start, out


def _pin_one_core() -> int | None:
    """Run on a single core (the measurement is per core); returns it, None if unsupported."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    return core


def run(args: argparse.Namespace) -> int:
    folders = sorted(p for p in args.fixtures.iterdir() if p.is_dir())
    if not folders:
        print(f"bench-shards: no scenario folders in {args.fixtures}")
        return 1
    core = _pin_one_core()

    warm, _ = _timed(lambda: [_windows(load_scenario(f)) for f in folders])  # JIT or cache
    wall = time.perf_counter()
    stages = ("load", "encode", "windows", "decode", "decoded_windows")
    times: dict[str, dict[str, list[float]]] = {f.name: {s: [] for s in stages} for f in folders}
    sizes: dict[str, int] = {}
    for _ in range(args.repeat):
        for folder in folders:
            t = times[folder.name]
            elapsed, record = _timed(lambda folder=folder: load_scenario(folder))
            t["load"].append(elapsed)
            elapsed, blob = _timed(lambda record=record: encode_record(record))
            t["encode"].append(elapsed)
            t["windows"].append(_timed(lambda record=record: _windows(record))[0])
            elapsed, decoded = _timed(lambda blob=blob: decode_record(blob))
            t["decode"].append(elapsed)
            t["decoded_windows"].append(_timed(lambda decoded=decoded: _windows(decoded))[0])
            sizes[folder.name] = len(blob)
    av2_times: dict[str, list[float]] = {f.name: [] for f in folders}
    for _ in range(args.av2_repeat):
        for folder in folders:
            parquet, map_json = scenario_paths(folder)
            av2_times[folder.name].append(_timed(lambda parquet=parquet, map_json=map_json: (
                load_argoverse_scenario_parquet(parquet),
                ArgoverseStaticMap.from_json(map_json)))[0])

    wall = time.perf_counter() - wall
    per_fixture = {}
    for folder in folders:
        median = {s: 1e3 * statistics.median(v) for s, v in times[folder.name].items()}
        best = {s: 1e3 * min(v) for s, v in times[folder.name].items()}
        raw = sum(p.stat().st_size for p in scenario_paths(folder))
        per_fixture[folder.name] = {
            **{f"{s}_ms": round(v, 3) for s, v in median.items()},
            "ours_ms": round(median["load"] + median["encode"] + median["windows"], 3),
            "ours_min_ms": round(best["load"] + best["encode"] + best["windows"], 3),
            "reader_ms": round(median["decode"] + median["decoded_windows"], 3),
            "av2_loaders_ms": round(1e3 * statistics.median(av2_times[folder.name]), 3),
            "encoded_bytes": sizes[folder.name],
            "raw_bytes": raw,
        }
    mean = {key: round(statistics.fmean(f[key] for f in per_fixture.values()), 3)
            for key in next(iter(per_fixture.values()))}
    hours = AV2_SCENARIOS * mean["ours_ms"] / 1e3 / args.cores / 3600
    result = {
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "cpu_count": os.cpu_count(), "pinned_core": core,
                    "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None},
        "method": {"repeat": args.repeat, "av2_repeat": args.av2_repeat,
                   "clock": "thread CPU time", "wall_s": round(wall, 3),
                   "statistic": "median per fixture, mean over fixtures",
                   "ours": "load_scenario + encode_record + cut_window for all frames of "
                           + ", ".join(v.name for v in _VARIANTS),
                   "reader": "decode_record + the same windows",
                   "warmup_s": round(warm, 3)},
        "per_fixture": per_fixture,
        "average": mean,
        "targets": {"ms_per_scenario": TARGET_MS, "bytes_per_scenario": TARGET_BYTES,
                    "ms_met": mean["ours_ms"] <= TARGET_MS,
                    "ms_met_best": mean["ours_min_ms"] <= TARGET_MS,
                    "bytes_met": mean["encoded_bytes"] <= TARGET_BYTES},
        "projection": {"scenarios": AV2_SCENARIOS, "cores": args.cores,
                       "hours": round(hours, 3),
                       "encoded_gb": round(AV2_SCENARIOS * mean["encoded_bytes"] / 1e9, 2)},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))

    header = (f"{'scenario':10} {'load':>6} {'encode':>6} {'windows':>7} {'ours':>6} "
              f"{'best':>6} {'av2':>7} {'reader':>6} {'bytes':>7} {'raw':>8}")
    print(header)
    for name, f in [*per_fixture.items(), ("average", mean)]:
        print(f"{name[:10]:10} {f['load_ms']:6.2f} {f['encode_ms']:6.2f} {f['windows_ms']:7.2f} "
              f"{f['ours_ms']:6.2f} {f['ours_min_ms']:6.2f} {f['av2_loaders_ms']:7.2f} "
              f"{f['reader_ms']:6.2f} "
              f"{f['encoded_bytes']:7.0f} {f['raw_bytes']:8.0f}")
    print(f"bench-shards: {mean['ours_ms']:.2f} ms/scenario on one core, median "
          f"({mean['ours_min_ms']:.2f} best; target {TARGET_MS}), "
          f"{mean['av2_loaders_ms'] / mean['ours_ms']:.0f}x faster than av2's loaders alone; "
          f"{mean['encoded_bytes'] / 1e3:.1f} KB/scenario (target {TARGET_BYTES / 1e3:.0f}); "
          f"AV2 ({AV2_SCENARIOS} scenarios) on {args.cores} cores: {hours * 60:.1f} min -> "
          f"{args.out}")
    return 0

"""``tempens gpu-check``: the GPU path measured in one command, on the shared fixtures.

Four parts, each reusing a benchmark's own functions, each with the device's peak memory
(``torch.cuda.max_memory_allocated``, reset before the part; null on the CPU):

- ``bench_model``: the base's eval forward and training step on the austin parity scene;
- ``cache_queries``: the fixtures' shards (built with ``tempens shards`` into a temporary
  folder) cached on the CPU and on the device, windows per second of each and the largest
  difference between the two caches' mode queries (float32 caches, so the comparison is
  not float16 rounding);
- ``train_agg_epoch``: one training epoch of the aggregation decoder on the device's cache;
- ``bench_online``: per-frame latency at the paper's dense scene (190 agents, 169 polygons):
  single frame, TE full and TE incremental, beside the paper's 80 / 108 ms.

``--tiny`` runs the same code at sizes the test suite can afford (the ``small`` base, one
scenario, a small dense scene); its figures measure nothing but that the path works.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from distributed import Client, LocalCluster

from model.qcnet.checkpoint import save_base
from model.qcnet.config import QCNetConfig
from model.qcnet.network import QCNet
from model.variant import get_variant
from pipeline.bench import online
from pipeline.bench.agg import time_epoch
from pipeline.bench.harness import (
    AV2_FIXTURES,
    PARITY,
    Host,
    Timings,
    add_out,
    fixture_shards,
    measure,
    timed,
    write_result,
)
from pipeline.bench.model import REFERENCE_SCENARIO, measure_setting
from pipeline.cache import command as cache_command
from pipeline.cache.reader import QueryCache
from pipeline.online.scenes import synthetic_drive, synthetic_map
from pipeline.options import add_device

VARIANT = "50_60"  # the parity checkpoint's
CACHE_TOLERANCE = 1e-3
PAPER_GPU = "RTX 4090"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_device(parser, default="cuda")
    parser.add_argument("--tiny", action="store_true",
                        help="test-suite sizes: small base, one scenario, a small dense scene")
    parser.add_argument("--av2-fixtures", type=Path, default=AV2_FIXTURES,
                        help="AV2 folder holding val/ scenario folders")
    parser.add_argument("--parity", type=Path, default=PARITY,
                        help="folder of features_<id>.npz and qcnet_av2_random.ckpt")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    add_out(parser, "gpu-check")


def part_bench_model(device: torch.device, parity: Path, tiny: bool) -> dict[str, Any]:
    size = "small" if tiny else "full"
    out: dict[str, Any] = {"size": size, "scenario": REFERENCE_SCENARIO}
    for mode in ("eval", "train"):
        with measure(device) as m:
            res = measure_setting({
                "scenario": REFERENCE_SCENARIO, "threads": torch.get_num_threads(),
                "mode": mode, "size": size, "fixtures": str(parity),
                "repeats": 1 if tiny else 5, "warmup": 1, "device": str(device)})
        out["eval_forward" if mode == "eval" else "train_step"] = {
            "seconds": m.seconds, "peak_gpu_mib": m.peak_gpu_mib,
            "median_ms": 1e3 * res["median_s"], "min_ms": 1e3 * res["min_s"],
            "agents": res["agents"], "polygons": res["polygons"]}
    return out


def build_cache(shards: Path, out: Path, ckpt: Path, device: str, limit: int | None,
                client: Client, build: str = "shared") -> dict[str, Any]:
    """``cache-queries`` of the val split on ``device`` -> its path, windows and seconds."""
    plan = cache_command.plan_cache(cache_command.CacheSpec(
        VARIANT, "val", ckpt, shards, out, dtype="float32", device=device,
        scenarios_per_part=1, build=build, limit=limit))
    [(attrs, _)], seconds = timed(lambda: cache_command.build_caches(client, [plan]))
    windows = attrs["num_scenes"] * get_variant(VARIANT).num_frames
    return {"path": str(plan.path), "samples": attrs["num_samples"], "windows": windows,
            "seconds": seconds, "windows_per_s": windows / seconds}


def cache_difference(a: Path, b: Path) -> dict[str, float]:
    """Largest absolute differences between two caches of the same samples."""
    ca, cb = QueryCache(a), QueryCache(b)
    if len(ca) != len(cb):
        raise RuntimeError(f"{a} holds {len(ca)} samples, {b} {len(cb)}")
    ba, bb = ca.read(np.arange(len(ca))), cb.read(np.arange(len(cb)))
    return {key: float((getattr(ba, key) - getattr(bb, key)).abs().max()) if len(ca) else 0.0
            for key in ("mode_queries", "traj", "pi")}


def part_cache(device: torch.device, fixtures: Path, parity: Path, work: Path, tiny: bool
               ) -> tuple[dict[str, Any], Path]:
    limit = 1 if tiny else None
    shards = fixture_shards(work / "shards", limit, av2_root=fixtures)
    ckpt = parity / "qcnet_av2_random.ckpt"
    if tiny:
        torch.manual_seed(0)
        ckpt = work / "small-base.ckpt"
        save_base(QCNet(QCNetConfig.for_variant(get_variant(VARIANT), "small")), ckpt)
    out: dict[str, Any] = {"base": "small, random init" if tiny else str(ckpt),
                           "dtype": "float32"}
    # One in-process worker: the check runs on one GPU, and the driver holds its memory
    # counters only for work done in its own process.
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        out["cpu"] = build_cache(shards, work / "cache-cpu", ckpt, "cpu", limit, client)
        with measure(device) as m:
            out["device"] = build_cache(shards, work / "cache-device", ckpt, str(device),
                                        limit, client)
        out["device"]["peak_gpu_mib"] = m.peak_gpu_mib
        # The reference build on the device, for the shared build's ratio there.
        out["device_plain"] = build_cache(shards, work / "cache-device-plain", ckpt,
                                          str(device), limit, client, build="plain")
    out["shared_over_plain_build"] = out["device"]["seconds"] / out["device_plain"]["seconds"]
    diff = cache_difference(Path(out["cpu"]["path"]), Path(out["device"]["path"]))
    out["max_abs_diff_vs_cpu"] = diff
    out["tolerance"] = CACHE_TOLERANCE
    out["agrees"] = diff["mode_queries"] <= CACHE_TOLERANCE
    return out, Path(out["device"]["path"])


def part_train_agg(device: torch.device, cache: Path) -> dict[str, Any]:
    with measure(device) as m:
        res = time_epoch(cache, get_variant(VARIANT), "add", 32, device)
    return {**res, "peak_gpu_mib": m.peak_gpu_mib}


def part_online(device: torch.device, tiny: bool) -> dict[str, Any]:
    variant = get_variant(VARIANT)
    size = "small" if tiny else "full"
    agents, polygons = (20, 20) if tiny else (190, 169)
    warmup, frames = (1, 2) if tiny else (2, 5)
    base, agg, weights = online.build_models(variant, size)
    first = variant.num_historical_steps - 1
    rng = np.random.default_rng(0)
    map_features = synthetic_map(rng, polygons)
    stream = list(synthetic_drive(rng, agents, first + warmup + frames))
    with measure(device) as m:
        predictors = online.make_predictors(base, agg, variant, map_features, device)
        times, _ = online.run_streams(predictors, stream, first, warmup)
    out: dict[str, Any] = {"size": size, "weights": weights, "agents": agents,
                           "polygons": polygons, "timed_frames": frames}
    for setting, _, _ in online.SETTINGS:
        out[f"{setting}_ms"] = 1e3 * Timings(tuple(times[setting])).median
    out["paper_ms"] = {"single": online.PAPER_SINGLE_MS, "te": online.PAPER_TE_MS,
                       "card": PAPER_GPU}
    out["peak_gpu_mib"] = m.peak_gpu_mib
    return out


def goals(report: dict[str, Any]) -> dict[str, Any]:
    """The issue's three goals, judged on this run (meaningful on a GPU at full size)."""
    o = report["bench_online"]
    return {
        "te_incremental_within_single": o["te_incremental_ms"] <= o["single_full_ms"],
        "single_within_80ms": o["single_full_ms"] <= online.PAPER_SINGLE_MS,
        "caches_agree_1e-3": report["cache_queries"]["agrees"],
        "shared_cache_within_half_of_plain":
            report["cache_queries"]["shared_over_plain_build"] <= 0.5,
    }


def resolve(device: str) -> torch.device | None:
    """The device to check, or None when CUDA is asked for and absent."""
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        return None
    return dev


def run(args: argparse.Namespace) -> int:
    device = resolve(args.device)
    if device is None:
        print(f"gpu-check: no GPU present (torch.cuda.is_available() is false, torch "
              f"{torch.__version__}); --device cpu runs the same path on the CPU",
              file=sys.stderr)
        return 1
    torch.set_num_threads(args.threads)
    host = Host.capture()
    report: dict[str, Any] = {
        "device": str(device),
        "card": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
        "torch": host.torch, "machine": host.cpu,
        "tiny": args.tiny, "threads": args.threads,
    }

    def parts() -> None:
        report["bench_model"] = part_bench_model(device, args.parity, args.tiny)
        with tempfile.TemporaryDirectory(prefix="gpu-check-") as tmp:
            report["cache_queries"], cache = part_cache(device, args.av2_fixtures, args.parity,
                                                        Path(tmp), args.tiny)
            report["train_agg_epoch"] = part_train_agg(device, cache)
        report["bench_online"] = part_online(device, args.tiny)
        report["goals"] = goals(report)

    report["wall_s"] = timed(parts)[1]
    # The JSON is the whole output (the last thing printed), so no closing line after it.
    print(write_result(args.out, report))
    return 0

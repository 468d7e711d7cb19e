"""``tempens bench-model``: forward and training-step timings of the base model.

Each (scenario, threads, mode) setting runs in its own subprocess so that its peak
resident memory (``ru_maxrss``) and thread count are its own.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipeline.options import add_device, data_path

# The reference implementation's eval forward on the austin fixture, 2 threads, this machine.
REFERENCE_FORWARD_S = 0.48
REFERENCE_SCENARIO = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
_DEFAULT_FIXTURES = Path(__file__).resolve().parents[2].parent / "shared" / "qcnet-parity"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--fixtures", type=Path, default=_DEFAULT_FIXTURES,
                        help="folder of features_<id>.npz (and qcnet_av2_random.ckpt)")
    parser.add_argument("--out", type=Path, default=data_path("bench", "model.json"))
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per setting")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--size", choices=["full", "small"], default="full")
    parser.add_argument("--scenarios", nargs="*", default=None, help="scenario ids (all)")
    parser.add_argument("--modes", nargs="+", choices=["eval", "train"],
                        default=["eval", "train"])
    add_device(parser)
    parser.add_argument("--memory-epochs", type=int, default=8,
                        help="epochs over all fixtures for the memory-growth run (0: skip)")


def _build_model(fixtures: Path, size: str) -> torch.nn.Module:
    from model.checkpoint import load_base
    from model.config import QCNetConfig
    from model.qcnet import QCNet
    from model.variant import V50_60

    ckpt = fixtures / "qcnet_av2_random.ckpt"
    if size == "full" and ckpt.exists():
        return load_base(ckpt)
    torch.manual_seed(0)
    return QCNet(QCNetConfig.for_variant(V50_60, size=size))


def _sync(device: torch.device) -> None:
    """Wait for the device: CUDA calls return before their kernels finish."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _measure(setting: dict[str, Any]) -> dict[str, Any]:
    """Run one setting in this process and return its timings."""
    from model.batch import collate, to_device
    from model.losses import qcnet_loss

    torch.set_num_threads(setting["threads"])
    device = torch.device(setting.get("device", "cpu"))
    fixtures = Path(setting["fixtures"])
    model = _build_model(fixtures, setting["size"]).to(device)
    with np.load(fixtures / f"features_{setting['scenario']}.npz") as data:
        scene = {k: data[k] for k in data.files if not k.startswith("vocab_")}
    batch = to_device(collate([scene]), device)
    times = []
    if setting["mode"] == "eval":
        model.eval()
        with torch.inference_mode():
            for n in range(setting["warmup"] + setting["repeats"]):
                _sync(device)
                start = time.perf_counter()
                model(batch)
                _sync(device)
                if n >= setting["warmup"]:
                    times.append(time.perf_counter() - start)
    else:
        model.train()
        optimizer = torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=1e-4)
        for n in range(setting["warmup"] + setting["repeats"]):
            _sync(device)
            start = time.perf_counter()
            optimizer.zero_grad(set_to_none=True)
            loss = qcnet_loss(model(batch), batch, model.config)["total"]
            loss.backward()
            optimizer.step()
            _sync(device)
            if n >= setting["warmup"]:
                times.append(time.perf_counter() - start)
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    return {
        **{k: setting[k] for k in ("scenario", "threads", "mode", "size")},
        "agents": int(batch["agent__position"].shape[0]),
        "polygons": int(batch["map_polygon__position"].shape[0]),
        "median_s": statistics.median(times),
        "min_s": min(times),
        "times_s": times,
        "peak_rss_mib": peak_kib / 1024,
        "device": str(device),
        "peak_gpu_mib": (torch.cuda.max_memory_allocated(device) / 2**20
                         if device.type == "cuda" else None),
    }


def _memory_growth(setting: dict[str, Any]) -> dict[str, Any]:
    """Train on every fixture scene for some epochs; resident memory after each epoch.

    Scenes of different sizes in a shuffled order are what fragments an allocator, so each
    epoch visits all of them, one per step, in a new order.
    """
    from model.batch import collate
    from model.losses import qcnet_loss
    from pipeline.train.memory import peak_resident_mib, resident_mib

    torch.set_num_threads(setting["threads"])
    fixtures = Path(setting["fixtures"])
    model = _build_model(fixtures, setting["size"]).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=1e-4)
    batches = []
    for scenario in setting["scenarios"]:
        with np.load(fixtures / f"features_{scenario}.npz") as data:
            batches.append(collate([{k: data[k] for k in data.files
                                     if not k.startswith("vocab_")}]))
    rng = np.random.default_rng(0)
    rss, times = [], []
    for _ in range(setting["epochs"]):
        start = time.perf_counter()
        for i in rng.permutation(len(batches)):
            optimizer.zero_grad(set_to_none=True)
            qcnet_loss(model(batches[i]), batches[i], model.config)["total"].backward()
            optimizer.step()
        times.append(time.perf_counter() - start)
        rss.append(resident_mib())
    return {"mode": "memory", "size": setting["size"], "threads": setting["threads"],
            "scenarios": len(batches), "epoch_s": times, "rss_mib_per_epoch": rss,
            "peak_rss_mib": peak_resident_mib()}


def _run_subprocess(setting: dict[str, Any]) -> dict[str, Any]:
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline.train.bench", "--worker", json.dumps(setting)],
        capture_output=True, text=True, check=False, cwd=Path(__file__).resolve().parents[2],
    )
    if proc.returncode != 0:
        raise RuntimeError(f"bench worker failed for {setting}:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run(args: argparse.Namespace) -> int:
    fixtures: Path = args.fixtures
    scenarios = args.scenarios or sorted(
        p.name.removeprefix("features_").removesuffix(".npz")
        for p in fixtures.glob("features_*.npz")
    )
    if not scenarios:
        print(f"bench-model: no features_*.npz under {fixtures}", file=sys.stderr)
        return 1
    results = []
    print(f"{'scenario':10} {'A':>4} {'P':>4} {'mode':5} {'thr':>3} "
          f"{'median s':>9} {'min s':>7} {'peak MiB':>9}")
    for scenario in scenarios:
        for mode in args.modes:
            for threads in args.threads:
                setting = {"scenario": scenario, "threads": threads, "mode": mode,
                           "size": args.size, "fixtures": str(fixtures),
                           "repeats": args.repeats, "warmup": args.warmup,
                           "device": args.device}
                res = _run_subprocess(setting)
                results.append(res)
                print(f"{scenario[:8]:10} {res['agents']:4} {res['polygons']:4} {mode:5} "
                      f"{threads:3} {res['median_s']:9.3f} {res['min_s']:7.3f} "
                      f"{res['peak_rss_mib']:9.0f}", flush=True)
    summary: dict[str, Any] = {"reference_forward_s": REFERENCE_FORWARD_S}
    if args.memory_epochs:
        memory = _run_subprocess({"mode": "memory", "size": args.size, "threads": 1,
                                  "fixtures": str(fixtures), "scenarios": scenarios,
                                  "epochs": args.memory_epochs})
        rss = memory["rss_mib_per_epoch"]
        # The first epoch allocates the optimiser state and fills the allocator's pools;
        # growth is the trend after it (a least-squares slope: less swayed by one noisy epoch
        # than the last-minus-first difference).
        after = np.asarray(rss[1:])
        slope = float(np.polyfit(np.arange(len(after)), after, 1)[0]) if len(after) > 1 else 0.0
        memory["growth_after_first_epoch_mib"] = rss[-1] - rss[0]
        memory["slope_after_first_epoch_mib_per_epoch"] = slope
        memory["slope_frac_per_epoch"] = slope / rss[0]
        summary["training_memory"] = memory
        print(f"memory: resident MiB after each of {len(rss)} training epochs: "
              f"{' '.join(f'{r:.0f}' for r in rss)} (after the first: "
              f"{slope:+.1f} MiB per epoch)", flush=True)
    ref = [r for r in results if r["scenario"] == REFERENCE_SCENARIO and r["mode"] == "eval"
           and r["threads"] == 2 and r["size"] == "full"]
    if ref:
        summary["austin_forward_2threads_s"] = ref[0]["median_s"]
        summary["speedup_vs_reference"] = REFERENCE_FORWARD_S / ref[0]["median_s"]
    report = {
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "torch": torch.__version__, "cpu_count": torch.get_num_threads()},
        "summary": summary,
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    if ref:
        print(f"bench-model: austin eval forward {ref[0]['median_s']:.3f} s with 2 threads vs "
              f"reference {REFERENCE_FORWARD_S:.2f} s ({summary['speedup_vs_reference']:.2f}x); "
              f"wrote {args.out}")
    else:
        print(f"bench-model: wrote {args.out}")
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        task = json.loads(sys.argv[2])
        print(json.dumps(_memory_growth(task) if task["mode"] == "memory" else _measure(task)))
    else:
        sys.exit("usage: tempens bench-model [options]")

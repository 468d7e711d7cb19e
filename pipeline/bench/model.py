"""``tempens bench-model``: forward and training-step timings of the base model.

Each (scenario, threads, mode) setting runs in its own fresh process
(``harness.in_fresh_process``) so that its peak resident memory (``ru_maxrss``) and thread
count are its own.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.errors import InputError
from pipeline.bench.harness import (
    PARITY,
    Host,
    add_out,
    check_counts,
    cuda_peak_mib,
    in_fresh_process,
    peak_rss_mib,
    print_summary,
    rss_mib,
    time_calls,
    timed,
    write_result,
)
from pipeline.options import add_device

# The reference implementation's eval forward on the austin fixture, 2 threads, this machine.
REFERENCE_FORWARD_S = 0.48
REFERENCE_SCENARIO = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--fixtures", type=Path, default=PARITY,
                        help="folder of features_<id>.npz (and qcnet_av2_random.ckpt)")
    add_out(parser, "model")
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
    from model.qcnet.checkpoint import load_base
    from model.qcnet.config import QCNetConfig
    from model.qcnet.network import QCNet
    from model.variant import V50_60

    ckpt = fixtures / "qcnet_av2_random.ckpt"
    if size == "full" and ckpt.exists():
        return load_base(ckpt)
    torch.manual_seed(0)
    return QCNet(QCNetConfig.for_variant(V50_60, size=size))


def _scene(fixtures: Path, scenario: str) -> dict[str, np.ndarray]:
    """A parity scene's model inputs (its ``vocab_*`` entries are the reference's labels)."""
    with np.load(fixtures / f"features_{scenario}.npz") as data:
        return {k: data[k] for k in data.files if not k.startswith("vocab_")}


def measure_setting(setting: dict[str, Any]) -> dict[str, Any]:
    """Run one setting (scenario, threads, mode, size, fixtures, repeats, warmup, device) in
    this process and return its timings."""
    from model.qcnet.batch import collate, to_device
    from model.qcnet.losses import qcnet_loss

    torch.set_num_threads(setting["threads"])
    device = torch.device(setting.get("device", "cpu"))
    fixtures = Path(setting["fixtures"])
    model = _build_model(fixtures, setting["size"]).to(device)
    batch = to_device(collate([_scene(fixtures, setting["scenario"])]), device)
    loops = {"repeats": setting["repeats"], "warmup": setting["warmup"], "device": device}
    if setting["mode"] == "eval":
        model.eval()
        with torch.inference_mode():
            times = time_calls(lambda: model(batch), **loops)
    else:
        model.train()
        optimizer = torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=1e-4)

        def train_step() -> None:
            optimizer.zero_grad(set_to_none=True)
            qcnet_loss(model(batch), batch, model.config)["total"].backward()
            optimizer.step()

        times = time_calls(train_step, **loops)
    return {
        **{k: setting[k] for k in ("scenario", "threads", "mode", "size")},
        "agents": int(batch["agent__position"].shape[0]),
        "polygons": int(batch["map_polygon__position"].shape[0]),
        "median_s": times.median,
        "min_s": times.min,
        "times_s": list(times.seconds),
        "peak_rss_mib": peak_rss_mib(),
        "device": str(device),
        "peak_gpu_mib": cuda_peak_mib(device),
    }


def memory_growth(setting: dict[str, Any]) -> dict[str, Any]:
    """Train on every fixture scene for some epochs; resident memory after each epoch.

    Scenes of different sizes in a shuffled order are what fragments an allocator, so each
    epoch visits all of them, one per step, in a new order.
    """
    from model.qcnet.batch import collate
    from model.qcnet.losses import qcnet_loss

    torch.set_num_threads(setting["threads"])
    fixtures = Path(setting["fixtures"])
    model = _build_model(fixtures, setting["size"]).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=1e-4)
    batches = [collate([_scene(fixtures, scenario)]) for scenario in setting["scenarios"]]
    rng = np.random.default_rng(0)

    def epoch() -> None:
        for i in rng.permutation(len(batches)):
            optimizer.zero_grad(set_to_none=True)
            qcnet_loss(model(batches[i]), batches[i], model.config)["total"].backward()
            optimizer.step()

    rss, times = [], []
    for _ in range(setting["epochs"]):
        times.append(timed(epoch)[1])
        rss.append(rss_mib())
    return {"mode": "memory", "size": setting["size"], "threads": setting["threads"],
            "scenarios": len(batches), "epoch_s": times, "rss_mib_per_epoch": rss,
            "peak_rss_mib": peak_rss_mib()}


def run(args: argparse.Namespace) -> int:
    check_counts(args.repeats, args.warmup)
    if args.memory_epochs < 0:
        raise InputError(f"--memory-epochs must be >= 0, got {args.memory_epochs}")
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
                res = in_fresh_process(measure_setting, setting)
                results.append(res)
                print(f"{scenario[:8]:10} {res['agents']:4} {res['polygons']:4} {mode:5} "
                      f"{threads:3} {res['median_s']:9.3f} {res['min_s']:7.3f} "
                      f"{res['peak_rss_mib']:9.0f}", flush=True)
    summary: dict[str, Any] = {"reference_forward_s": REFERENCE_FORWARD_S}
    if args.memory_epochs:
        memory = in_fresh_process(memory_growth, {
            "mode": "memory", "size": args.size, "threads": 1, "fixtures": str(fixtures),
            "scenarios": scenarios, "epochs": args.memory_epochs})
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
    host = Host.capture()
    report = {
        # cpu_count: torch's intra-op threads here, as the key has always held.
        "machine": {"platform": host.platform, "processor": host.processor,
                    "torch": host.torch, "cpu_count": torch.get_num_threads()},
        "summary": summary,
        "results": results,
    }
    write_result(args.out, report)
    print_summary("bench-model", args.out, "" if not ref else (
        f"austin eval forward {ref[0]['median_s']:.3f} s with 2 threads vs reference "
        f"{REFERENCE_FORWARD_S:.2f} s ({summary['speedup_vs_reference']:.2f}x)"))
    return 0

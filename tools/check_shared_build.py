"""Compare the shared and the plain cache builds on every scenario of a split.

Runs ``PartBuilder`` both ways on each scenario's M windows (in process, one thread) and
records, per stored array, the largest error scaled by the array's largest magnitude
(``|shared - plain| / max|plain|``), the figure the parity suite bounds by 1e-4. Integer
and boolean arrays must be equal.

    python tools/check_shared_build.py --shards data/v2/shards --split val \\
        --base-ckpt BASE --variant 50_60 --out docs/bench/shared-build-check.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from model.checkpoint import sha256_file
from model.qcnet.checkpoint import load_base
from model.variant import get_variant
from pipeline.cache.writer import PartBuilder
from pipeline.shards.reader import ShardStore
from pipeline.shards.windows import cut_window


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shards", type=Path, required=True)
    parser.add_argument("--split", default="val")
    parser.add_argument("--base-ckpt", type=Path, required=True)
    parser.add_argument("--variant", default="50_60")
    parser.add_argument("--agents", default="focal")
    parser.add_argument("--limit", type=int, default=None)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    torch.set_num_threads(1)
    variant = get_variant(args.variant)
    model = load_base(args.base_ckpt, variant=variant)
    store = ShardStore(args.shards, args.split)
    eligible = list(dict.fromkeys(s for s, _ in store.windows(variant, [variant.latest_step])))
    eligible = eligible[:args.limit]
    worst: dict[str, float] = {}
    unequal: list[str] = []
    started = time.perf_counter()
    with torch.inference_mode():
        for n, index in enumerate(eligible):
            record = store.record(index)
            windows = [cut_window(record, variant.num_historical_steps,
                                  variant.num_future_steps, c) for c in variant.frame_steps]
            arrays = {}
            for build in ("shared", "plain"):
                builder = PartBuilder(model, variant, args.agents, True, "cpu", None,
                                      build=build)
                builder.add_windows(store.scenario_ids[index], lambda w=windows: w)
                arrays[build] = builder.finish()
            for key, plain in arrays["plain"].items():
                shared = arrays["shared"][key]
                if np.issubdtype(plain.dtype, np.floating):
                    scale = max(float(np.abs(plain).max(initial=0.0)), 1e-12)
                    error = float(np.abs(shared - plain).max(initial=0.0)) / scale
                    worst[key] = max(worst.get(key, 0.0), error)
                elif not np.array_equal(shared, plain):
                    unequal.append(f"{store.scenario_ids[index]}/{key}")
            if (n + 1) % 50 == 0 or n + 1 == len(eligible):
                print(f"{n + 1}/{len(eligible)} scenarios, worst scaled error "
                      f"{max(worst.values()):.2e}", flush=True)
                # Written as it goes, so that a stopped check still reports what it compared.
                report = {"shards": str(args.shards), "split": args.split,
                          "variant": variant.name, "base_ckpt": str(args.base_ckpt),
                          "base_sha256": sha256_file(args.base_ckpt),
                          "base_config": model.config.to_hparams(), "agents": args.agents,
                          "scenarios": n + 1, "of": len(eligible), "worst_scaled_error": worst,
                          "unequal_exact_arrays": unequal,
                          "seconds": time.perf_counter() - started}
                args.out.parent.mkdir(parents=True, exist_ok=True)
                args.out.write_text(json.dumps(report, indent=1, sort_keys=True))
    print(f"check_shared_build: {len(eligible)} scenarios, worst scaled error "
          f"{max(worst.values()):.2e} ({max(worst, key=worst.get)}), "
          f"{len(unequal)} unequal exact arrays -> {args.out}")


if __name__ == "__main__":
    main()

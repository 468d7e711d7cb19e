"""``tempens synth``: generate the synthetic AV2 world on Dask.

Writes ``<out>/{train,val,test}/<scenario_id>/`` in the AV2 motion-forecasting layout and
``<out>/synth.json`` with the generation parameters. Rerunning with the same parameters
resumes (finished scenarios are skipped); other parameters on an existing output are refused.

Default size: 4000 training scenarios, enough for the small base model of the training stage,
plus 500 validation and 500 test scenarios; at about 25 scenarios/s on two cores that takes a
few minutes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from distributed import as_completed
from tqdm import tqdm

from pipeline.cluster import ClusterSpec, add_cluster_arguments, dask_client
from pipeline.options import data_path
from pipeline.synth.scenario import SPLITS
from pipeline.synth.writer import run_batch

#: Bump when the generator changes what it writes for a given seed.
SYNTH_VERSION = 1
DEFAULT_COUNTS = {"train": 4000, "val": 500, "test": 500}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=data_path("av2-synth"),
                        help="output root (default: data/av2-synth)")
    for split in SPLITS:
        parser.add_argument(f"--{split}", type=int, default=DEFAULT_COUNTS[split],
                            help=f"{split} scenarios (default: {DEFAULT_COUNTS[split]})")
    parser.add_argument("--seed", type=int, default=2024, help="world seed (default: 2024)")
    parser.add_argument("--batch-size", type=int, default=50,
                        help="scenarios per Dask task (default: 50)")
    add_cluster_arguments(parser)


def parameters(seed: int, counts: dict[str, int]) -> dict:
    """What ``synth.json`` records; an existing output must match it exactly."""
    return {"format": "av2-motion-forecasting", "generator": "tempens synth",
            "version": SYNTH_VERSION, "seed": seed, "counts": counts}


def prepare_output(out: Path, seed: int, counts: dict[str, int]) -> None:
    """Check the arguments and the output root, then record the parameters.

    Raises ValueError before anything is written when the counts or seed are invalid, the
    root is not writable, or it holds something other than this very generation.
    """
    for split, count in counts.items():
        if count < 0:
            raise ValueError(f"--{split} must be >= 0, got {count}")
    if seed < 0:
        raise ValueError(f"--seed must be >= 0, got {seed}")
    wanted = parameters(seed, counts)
    record = out / "synth.json"
    if out.exists():
        if not out.is_dir():
            raise ValueError(f"{out} exists and is not a directory")
        if record.exists():
            found = json.loads(record.read_text())
            if found != wanted:
                raise ValueError(
                    f"{out} holds a world generated with seed {found.get('seed')}, counts "
                    f"{found.get('counts')} (generator version {found.get('version')}), not "
                    f"seed {seed}, counts {counts} (version {SYNTH_VERSION}); remove it or "
                    f"choose another --out")
        elif any(out.iterdir()):
            raise ValueError(f"{out} is not empty and holds no synth.json; choose another --out")
    existing = next(p for p in (out, *out.parents) if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"cannot write to {out}: {existing} is not a writable directory")
    created = [p for p in (out, *out.parents) if not p.exists()]
    try:
        for split in SPLITS:
            (out / split).mkdir(parents=True, exist_ok=True)
        tmp = out / ".synth.json.tmp"
        tmp.write_text(json.dumps(wanted, indent=2, sort_keys=True) + "\n")
        os.replace(tmp, record)
    except OSError as error:
        for path in [out / split for split in SPLITS] + created:  # undo, deepest first
            if path.is_dir() and not any(path.iterdir()):
                path.rmdir()
        raise ValueError(f"cannot write to {out}: {error}") from error


@dataclass(frozen=True)
class SynthSpec:
    """A synthetic world: its root, seed and split sizes (a scenario is a function of seed,
    split and index, so two worlds with one seed share scenarios)."""

    out: Path
    seed: int = 2024
    train: int = DEFAULT_COUNTS["train"]
    val: int = DEFAULT_COUNTS["val"]
    test: int = DEFAULT_COUNTS["test"]
    batch_size: int = 50  # scenarios per Dask task
    cluster: ClusterSpec = ClusterSpec()

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> SynthSpec:
        return cls(args.out, args.seed, *(getattr(args, s) for s in SPLITS), args.batch_size,
                   ClusterSpec.from_args(args))


def run(args: argparse.Namespace) -> int:
    try:
        generate(SynthSpec.from_args(args))
    except ValueError as error:
        print(f"tempens synth: error: {error}", file=sys.stderr)
        return 2
    return 0


def generate(spec: SynthSpec) -> None:
    """Write the world under ``spec.out`` (resuming one of the same parameters)."""
    counts = {split: getattr(spec, split) for split in SPLITS}
    if spec.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {spec.batch_size}")
    prepare_output(spec.out, spec.seed, counts)
    total = sum(counts.values())
    started = time.perf_counter()
    written = skipped = 0
    with dask_client(spec.cluster) as client:
        futures = [client.submit(run_batch, str(spec.out), spec.seed, split, start,
                                 min(start + spec.batch_size, count), pure=False)
                   for split, count in counts.items()
                   for start in range(0, count, spec.batch_size)]
        with tqdm(total=total, unit="scenario", desc="synth", file=sys.stderr) as bar:
            for future in as_completed(futures):
                result = future.result()
                written += result.written
                skipped += result.skipped
                bar.update(result.written + result.skipped)
    elapsed = time.perf_counter() - started
    split_text = ", ".join(f"{split} {count}" for split, count in counts.items())
    resumed = f", {skipped} already there" if skipped else ""
    print(f"synth: {total} scenarios ({split_text}) in {elapsed:.1f} s, "
          f"{written / max(elapsed, 1e-9):.1f} scenarios/s{resumed} -> {spec.out}")

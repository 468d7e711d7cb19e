"""``tempens train-bases``: K base instances, each ``tempens train-base`` as one Dask task.

Members differ by seed and/or number of epochs (the paper's three instances differ in their
epochs). Member i runs ``train-base`` with the options after ``--`` (the same for every
member) plus its own ``--seed``, ``--epochs`` (when ``--epochs`` is given here) and
``--out <out-root>/base-<variant>-<config>-s<seed>[-e<epochs>]``, the name ``train-base``
gives a run by default. A member whose ``base.ckpt`` exists is skipped by ``train-base``.

Each worker runs one member at a time with ``--threads-per-worker`` torch threads; with one
GPU, ``--workers 1`` trains them one after the other.

    tempens train-bases --seeds 2024 2025 --out-root data/checkpoints -- \\
        --variant 50_60 --config small --shards data/shards --epochs 4
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import torch
from distributed import as_completed

from model.errors import InputError
from model.variant import get_variant
from pipeline.cluster import ClusterSpec, add_cluster_arguments, dask_client
from pipeline.ensemble.members import forwarded
from pipeline.options import data_path
from pipeline.train import command as train_base


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seeds", type=int, nargs="+", required=True,
                        help="one seed per member (or one for all)")
    parser.add_argument("--epochs", type=int, nargs="+", default=None,
                        help="epochs per member (or one for all; default: train-base's)")
    parser.add_argument("--out-root", type=Path, default=data_path("checkpoints"),
                        help="folder of the members' run folders")
    add_cluster_arguments(parser)
    parser.add_argument("base_args", nargs=argparse.REMAINDER,
                        help="after --: train-base options shared by every member")


def member_specs(seeds: list[int], epochs: list[int] | None) -> list[tuple[int, int | None]]:
    """(seed, epochs) per member: lists of one value are broadcast to the other's length."""
    epochs_or_none: list[int | None] = list(epochs) if epochs else [None]
    n = max(len(seeds), len(epochs_or_none))
    if {len(seeds), len(epochs_or_none)} - {1, n}:
        raise InputError(f"{len(seeds)} seeds and {len(epochs_or_none)} epochs; "
                         "give one value or one per member")
    specs = list(zip(seeds * (n // len(seeds)),
                     epochs_or_none * (n // len(epochs_or_none)), strict=True))
    if len(set(specs)) < n:
        raise InputError(f"members repeat: {specs}")
    return specs


def member_runs(args: argparse.Namespace) -> list[train_base.TrainBaseSpec]:
    """One ``train-base`` spec per member, parsed (and so checked) here in the driver."""
    owned = ("--seed", "--out", *(("--epochs",) if args.epochs else ()))
    shared = forwarded(args.base_args, owned, "train-bases")
    parser = argparse.ArgumentParser(prog="tempens train-bases -- (train-base options)")
    train_base.add_arguments(parser)
    common = train_base.TrainBaseSpec.from_args(parser.parse_args(shared))
    prefix = f"base-{get_variant(common.variant).name}-{common.config}"
    out = []
    for seed, epochs in member_specs(args.seeds, args.epochs):
        name = f"{prefix}-s{seed}" + (f"-e{epochs}" if epochs else "")
        out.append(dataclasses.replace(common, seed=seed, out=args.out_root / name,
                                       epochs=epochs or common.epochs))
    return out


def train_member(spec: train_base.TrainBaseSpec, threads: int) -> str:
    """The Dask task: one member's ``train-base`` in this worker process -> its base.ckpt."""
    torch.set_num_threads(threads)
    return str(train_base.train_base(spec))


def run(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    members = member_runs(args)
    failed = []
    with dask_client(ClusterSpec.from_args(args)) as client:
        futures = {client.submit(train_member, spec, args.threads_per_worker, pure=False):
                   spec.run_folder.name for spec in members}
        for future in as_completed(list(futures)):
            try:
                print(f"train-bases: {futures[future]} -> {future.result()}")
            except Exception as err:  # the others go on; the command fails at the end
                print(f"train-bases: {futures[future]} failed: {type(err).__name__}: {err}")
                failed.append(futures[future])
    print(f"train-bases: {len(members) - len(failed)} of {len(members)} members in "
          f"{time.perf_counter() - started:.0f} s under {args.out_root}")
    return 1 if failed else 0

"""Dask cluster options shared by every distributed stage."""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import os
from collections.abc import Iterator
from dataclasses import dataclass

from distributed import Client, LocalCluster, Nanny, Scheduler, SpecCluster


@dataclass(frozen=True)
class ClusterSpec:
    """Where a distributed stage runs: an existing scheduler, else a LocalCluster."""

    scheduler: str | None = None
    workers: int | None = None  # LocalCluster worker processes (None: one per core or GPU)
    threads_per_worker: int = 1

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ClusterSpec:
        return cls(args.scheduler, args.workers, args.threads_per_worker)


def path_tag(path: str | os.PathLike) -> str:
    """Eight hex digits of ``path`` (resolved), for task keys that must differ per output."""
    return hashlib.blake2s(str(os.path.abspath(path)).encode(), digest_size=4).hexdigest()


def add_cluster_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scheduler", default=os.environ.get("DASK_SCHEDULER_ADDRESS"),
                        help="address of an existing Dask scheduler (default: a LocalCluster; "
                             "also read from DASK_SCHEDULER_ADDRESS)")
    parser.add_argument("--workers", type=int, default=None,
                        help="LocalCluster worker processes (default: one per core, or one "
                             "per GPU for a GPU stage on a machine with several)")
    parser.add_argument("--threads-per-worker", type=int, default=1)


def gpu_worker_env(num_gpus: int, visible: str | None = None) -> list[dict[str, str]]:
    """The environment of each of ``num_gpus`` workers, one per GPU, each pinned to its own.

    ``visible`` is this process's ``CUDA_VISIBLE_DEVICES``: worker i gets the i-th entry of
    it (an index or a GPU UUID), so a job already restricted to some GPUs stays on them.
    A pinned worker sees its GPU as ``cuda:0``, so the task's device stays ``cuda``.
    """
    if num_gpus < 1:
        return []
    ids = [v.strip() for v in visible.split(",") if v.strip()] if visible else []
    if not ids:
        ids = [str(i) for i in range(num_gpus)]
    if len(ids) < num_gpus:
        raise ValueError(f"{num_gpus} GPUs asked for but CUDA_VISIBLE_DEVICES={visible!r} "
                         f"names {len(ids)}")
    return [{"CUDA_VISIBLE_DEVICES": d} for d in ids[:num_gpus]]


def pinned_cluster(envs: list[dict[str, str]], threads_per_worker: int) -> SpecCluster:
    """A local cluster of one worker process per environment of ``envs``.

    The nanny sets the environment before the worker process imports anything, so CUDA
    initialises with only that worker's GPU visible.
    """
    workers = {f"gpu-{i}": {"cls": Nanny, "options": {"nthreads": threads_per_worker,
                                                        "env": env}}
               for i, env in enumerate(envs)}
    return SpecCluster(workers=workers, scheduler={"cls": Scheduler, "options": {
        "dashboard": False, "dashboard_address": None}})


def local_gpus(device: str | None) -> int:
    """GPUs a LocalCluster should spread over: all visible ones for ``auto``/``cuda``, else 0.

    An explicit ``cuda:i`` names one device, so it gets no per-GPU workers.
    """
    if device not in ("auto", "cuda"):
        return 0
    import torch  # only here: the CPU stages' clusters need no torch import

    return torch.cuda.device_count()


@contextlib.contextmanager
def dask_client(cluster: ClusterSpec, device: str | None = None) -> Iterator[Client]:
    """A client on ``cluster.scheduler``, else on a local cluster: one worker per GPU when
    the stage runs on GPUs (``device``) and there are several, else one per core."""
    if cluster.scheduler:
        with Client(cluster.scheduler) as client:
            yield client
        return
    gpus = local_gpus(device)
    if gpus > 1:
        if cluster.workers:
            gpus = min(gpus, cluster.workers)
        envs = gpu_worker_env(gpus, os.environ.get("CUDA_VISIBLE_DEVICES"))
        with pinned_cluster(envs, cluster.threads_per_worker) as local, \
                Client(local) as client:
            yield client
        return
    n_workers = cluster.workers or os.cpu_count() or 1
    # Any free port for the scheduler's HTTP server: its default, 8787, is taken by the
    # first of two stages that run at once, and the second warns about it.
    with LocalCluster(n_workers=n_workers, threads_per_worker=cluster.threads_per_worker,
                      processes=True, dashboard_address=":0") as local, Client(local) as client:
        yield client

"""Dask cluster options shared by every distributed stage."""

from __future__ import annotations

import argparse
import contextlib
import os
from collections.abc import Iterator

from distributed import Client, LocalCluster


def add_cluster_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scheduler", default=os.environ.get("DASK_SCHEDULER_ADDRESS"),
                        help="address of an existing Dask scheduler (default: a LocalCluster; "
                             "also read from DASK_SCHEDULER_ADDRESS)")
    parser.add_argument("--workers", type=int, default=None,
                        help="LocalCluster worker processes (default: one per core)")
    parser.add_argument("--threads-per-worker", type=int, default=1)


@contextlib.contextmanager
def dask_client(args: argparse.Namespace) -> Iterator[Client]:
    """A client on ``args.scheduler`` or on a LocalCluster sized to the machine."""
    if args.scheduler:
        with Client(args.scheduler) as client:
            yield client
        return
    n_workers = args.workers or os.cpu_count() or 1
    with LocalCluster(n_workers=n_workers, threads_per_worker=args.threads_per_worker,
                      processes=True, dashboard_address=None) as cluster, Client(cluster) as client:
        yield client

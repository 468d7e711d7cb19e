"""Suite-wide settings and fixtures."""

from collections.abc import Iterator

import pytest
import torch
from distributed import LocalCluster

# One intra-op thread per test process: the suite runs on 2 shared cores, where torch's
# default of one thread per core oversubscribes them and makes small kernels far slower.
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def scheduler() -> Iterator[str]:
    """Address of the suite's one LocalCluster (2 single-threaded worker processes), shared
    by the tests that run a stage on an existing cluster."""
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        yield cluster.scheduler_address

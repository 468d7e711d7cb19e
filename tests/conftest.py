"""Suite-wide settings and fixtures, and the one line naming missing shared fixtures."""

from collections.abc import Iterator
from pathlib import Path

import pytest
import shared_fixtures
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


@pytest.fixture(scope="session")
def parity_dir() -> Path:
    """``../shared/qcnet-parity`` (skips the test when it is missing)."""
    return shared_fixtures.require("qcnet-parity")


def pytest_terminal_summary(terminalreporter, exitstatus, config) -> None:
    absent = shared_fixtures.missing()
    if not absent:
        return
    skipped = [r for r in terminalreporter.stats.get("skipped", [])
               if shared_fixtures.SKIP_PREFIX in str(getattr(r, "longrepr", ""))]
    terminalreporter.write_line(shared_fixtures.summary_line(absent, len(skipped)),
                                yellow=True, bold=True)

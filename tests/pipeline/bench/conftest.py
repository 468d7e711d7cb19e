"""Fixtures of the bench tests: the console script, and tiny inputs built from the shared
fixtures (read in place, never copied).

Every bench runs once end to end as ``tempens <bench> ...`` in a subprocess, the way a user
runs it, on the smallest inputs that still exercise each of its sections.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from online_testing import SMALLEST, one_thread, record, variant  # noqa: F401
from shared_fixtures import AV2_FIXTURES, require

from pipeline.cli import main

Tempens = Callable[..., subprocess.CompletedProcess]


@pytest.fixture(scope="session")
def tempens() -> Tempens:
    """``tempens(*argv, code=0)``: the console script run to completion with exit status
    ``code``, no traceback, one intra-op thread (the suite's 2 cores are shared)."""
    script = Path(sys.executable).with_name("tempens")

    def run(*argv: str | Path, code: int = 0, timeout: float = 300
            ) -> subprocess.CompletedProcess:
        done = subprocess.run([str(script), *map(str, argv)], capture_output=True, text=True,
                              timeout=timeout, env={**os.environ, "OMP_NUM_THREADS": "1"})
        assert done.returncode == code and "Traceback" not in done.stderr, \
            f"exit {done.returncode}\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}"
        return done

    return run


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    """The four real AV2 scenarios' folder."""
    return require("av2-fixtures") / "val"


@pytest.fixture(scope="session")
def one_scenario(tmp_path_factory: pytest.TempPathFactory, fixtures_dir: Path) -> Path:
    """A folder holding only the smallest real scenario (``SMALLEST``, 38 agents), a link to
    its fixture folder."""
    root = tmp_path_factory.mktemp("one-scenario")
    (root / SMALLEST).symlink_to(fixtures_dir / SMALLEST, target_is_directory=True)
    return root


@pytest.fixture(scope="session")
def small_shards(tmp_path_factory: pytest.TempPathFactory, fixtures_dir: Path,
                 scheduler: str) -> Path:
    """Shards of the smallest scenario alone (``--limit 1``: the first id, sorted)."""
    out = tmp_path_factory.mktemp("bench") / "shards"
    assert main(["shards", "--root", str(AV2_FIXTURES), "--out", str(out), "--splits", "val",
                 "--limit", "1", "--scheduler", scheduler]) == 0
    return out

"""Shared fixtures: one small world generated once on a two-worker LocalCluster."""

from __future__ import annotations

from pathlib import Path

import pytest
from shared_fixtures import AV2_FIXTURES as FIXTURES
from shared_fixtures import require

from pipeline.cli import main

SEED = 7
COUNTS = {"train": 12, "val": 3, "test": 4}


def _scenario_dirs(root: Path) -> list[Path]:
    return sorted(p for p in root.glob("*/*") if p.is_dir() and not p.name.startswith("."))


@pytest.fixture(scope="session")
def synth_args(scheduler: str) -> list[str]:
    """``tempens synth`` options of the shared world, less ``--out``."""
    args = ["--seed", str(SEED), "--batch-size", "3", "--scheduler", scheduler]
    for split, count in COUNTS.items():
        args += [f"--{split}", str(count)]
    return args


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory: pytest.TempPathFactory, synth_args: list[str]) -> Path:
    """A world of 19 scenarios written by ``tempens synth`` through the cluster."""
    root = tmp_path_factory.mktemp("synth") / "av2-synth"
    assert main(["synth", "--out", str(root), *synth_args]) == 0
    return root


@pytest.fixture(scope="session")
def synth_dirs(synth_root: Path) -> list[Path]:
    """Every scenario folder of the shared world."""
    return _scenario_dirs(synth_root)


@pytest.fixture(scope="session")
def fixtures_root() -> Path:
    """Where the real AV2 scenarios lie (``../shared/av2-fixtures``)."""
    return require("av2-fixtures")


@pytest.fixture(scope="session")
def fixture_dirs() -> list[Path]:
    """The four real AV2 scenario folders."""
    require("av2-fixtures")
    dirs = _scenario_dirs(FIXTURES)
    assert len(dirs) == 4, f"expected the four AV2 fixtures under {FIXTURES}"
    return dirs


def files_of(folder: Path) -> tuple[Path, Path]:
    """The parquet and map JSON of a scenario folder."""
    sid = folder.name
    return folder / f"scenario_{sid}.parquet", folder / f"log_map_archive_{sid}.json"


@pytest.fixture(scope="session")
def scenario_files():
    """``files_of`` as a fixture, so test modules need not import this conftest."""
    return files_of

"""Fixtures for the shard tests: the four real AV2 scenarios, read in place from
``<repo>/../shared`` (never copied into the repo), and their records loaded once."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from shared_fixtures import AV2_FIXTURES, PARITY_DIR, require

from pipeline.shards.scenario import ScenarioRecord, load_scenario

FIXTURES = AV2_FIXTURES / "val"
FIXTURE_IDS = sorted(p.name for p in FIXTURES.iterdir()) if FIXTURES.is_dir() else []
AUSTIN = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"  # real AV2 forecasting scenario, the smallest


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    require("av2-fixtures")
    return FIXTURES


@pytest.fixture(scope="session")
def records(fixtures_dir) -> Callable[[str], ScenarioRecord]:
    """``records(id)``: the fixture's record, loaded once per session (treat as read-only)."""
    cache: dict[str, ScenarioRecord] = {}

    def get(scenario_id: str) -> ScenarioRecord:
        if scenario_id not in cache:
            cache[scenario_id] = load_scenario(fixtures_dir / scenario_id)
        return cache[scenario_id]

    return get


@pytest.fixture(scope="session")
def parity_features() -> Callable[[str], dict[str, np.ndarray]]:
    """``parity_features(id)``: the reference preprocessing output for a fixture."""
    def get(scenario_id: str) -> dict[str, np.ndarray]:
        with np.load(PARITY_DIR / f"features_{scenario_id}.npz") as data:
            return {k: data[k] for k in data.files}

    return get


@pytest.fixture(params=FIXTURE_IDS, ids=lambda s: s[:8])
def fixture_id(request) -> str:
    return request.param


@pytest.fixture
def austin() -> str:
    return AUSTIN


@pytest.fixture
def copy_fixture(fixtures_dir, tmp_path) -> Callable[[str], Path]:
    """``copy_fixture(id)``: a writable copy of a fixture folder under ``tmp_path``."""
    def copy(scenario_id: str) -> Path:
        out = tmp_path / scenario_id
        shutil.copytree(fixtures_dir / scenario_id, out)
        out.chmod(0o755)
        for path in out.iterdir():
            path.chmod(0o644)
        return out

    return copy

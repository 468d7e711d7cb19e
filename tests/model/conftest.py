"""Shared fixtures of the model tests: the QCNet parity fixture, read in place."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from qcnet_testing import CHECKPOINT, load_expected, load_features, synthetic_scene

from model.qcnet.checkpoint import load_base
from model.qcnet.network import QCNet


@pytest.fixture(scope="session")
def reference_model(parity_dir: Path) -> QCNet:
    """The fixture checkpoint loaded strictly, in eval mode."""
    return load_base(CHECKPOINT)


@pytest.fixture(scope="session")
def features(parity_dir: Path) -> Callable[[str], dict[str, np.ndarray]]:
    """Loader of fixture scenes by scenario id."""
    return load_features


@pytest.fixture(scope="session")
def expected(parity_dir: Path) -> Callable[[str], dict[str, np.ndarray]]:
    """Loader of the reference outputs by scenario id."""
    return load_expected


@pytest.fixture
def make_scene() -> Callable[..., dict[str, np.ndarray]]:
    """Factory of synthetic scenes: ``make_scene(seed, agents, polygons, steps, history)``."""

    def factory(
        seed: int, num_agents: int, num_polygons: int, num_steps: int, history: int
    ) -> dict[str, np.ndarray]:
        return synthetic_scene(
            np.random.default_rng(seed), num_agents, num_polygons, num_steps, history
        )

    return factory

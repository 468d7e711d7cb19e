"""Where the shared test fixtures lie (``<repo>/../shared``, read in place, never copied).

A test that needs one calls ``require(name)``: the folder, or a skip whose reason names it.
When any is missing, ``tests/conftest.py`` prints one summary line (``summary_line``) naming
the missing folders and how to get them, instead of a list of per-test skips.
"""

from __future__ import annotations

from pathlib import Path

import pytest

# The one definition of where ../shared lies; AV2_FIXTURES is re-exported for the tests.
from pipeline.options import AV2_FIXTURES as AV2_FIXTURES
from pipeline.options import SHARED

#: Each fixture folder and what it holds (each has a README saying how it was made).
FIXTURES: dict[str, str] = {
    "av2-fixtures": "four real AV2 motion-forecasting scenarios under val/",
    "qcnet-parity": "the reference QCNet's outputs and random-weight checkpoint",
}
SKIP_PREFIX = "shared fixture missing:"

PARITY_DIR = SHARED / "qcnet-parity"


def missing() -> list[str]:
    """Names of the fixture folders that are not there."""
    return [name for name in FIXTURES if not (SHARED / name).is_dir()]


def require(name: str) -> Path:
    """The fixture folder ``name``, or skip the test with a reason naming it."""
    if name not in FIXTURES:
        raise KeyError(name)
    path = SHARED / name
    if not path.is_dir():
        pytest.skip(f"{SKIP_PREFIX} ../shared/{name}")
    return path


def summary_line(absent: list[str], skipped: int) -> str:
    """The one line the suite prints when fixtures are missing."""
    names = ", ".join(f"{n}/ ({FIXTURES[n]})" for n in absent)
    return (f"{skipped} tests skipped: shared fixtures missing from {SHARED}: {names}. Copy "
            "the project's shared folder there, beside the repository (each fixture's README "
            "says how it was made; never copy them into the repository).")

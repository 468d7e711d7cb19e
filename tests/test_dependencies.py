"""``pyproject.toml`` declares exactly what the code imports.

The third-party top-level modules imported anywhere under ``model/`` and ``pipeline/`` (every
import statement, module-level or not; the standard library excluded), mapped to their
distributions, must be ``[project].dependencies``; what only the tests import must be the
``dev`` extra, beside the tools it lists for the suite itself.
"""

from __future__ import annotations

import ast
import importlib.metadata
import re
import sys
from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")

REPO = Path(__file__).resolve().parents[1]
#: Dev-extra entries that are tools, not imports: the timeout plugin and the linter.
DEV_TOOLS = {"pytest-timeout", "ruff"}


def normalise(requirement: str) -> str:
    name = re.match(r"[A-Za-z0-9._-]+", requirement.strip()).group(0)
    return re.sub(r"[-_.]+", "-", name).lower()


def third_party_modules(folders: list[Path], local: set[str]) -> set[str]:
    """Top-level names imported by the .py files under ``folders``, less stdlib and ``local``."""
    names = set()
    for folder in folders:
        for path in folder.rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    names |= {alias.name.split(".")[0] for alias in node.names}
                elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
                    names.add(node.module.split(".")[0])
    return {n for n in names
            if n not in sys.stdlib_module_names and n not in local and n != "__future__"}


def distributions(modules: set[str]) -> set[str]:
    """The installed distributions that provide ``modules``."""
    provided = importlib.metadata.packages_distributions()
    missing = sorted(m for m in modules if m not in provided)
    assert not missing, f"imported but not installed by any distribution: {missing}"
    return {normalise(provided[m][0]) for m in modules}


def declared() -> tuple[set[str], set[str]]:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    return ({normalise(r) for r in project["dependencies"]},
            {normalise(r) for r in project["optional-dependencies"]["dev"]})


def test_dependencies_are_what_the_code_imports():
    deps, _ = declared()
    used = distributions(third_party_modules([REPO / "model", REPO / "pipeline"],
                                             {"model", "pipeline"}))
    assert {"undeclared": used - deps, "unused": deps - used} == {
        "undeclared": set(), "unused": set()}


def test_dev_extra_is_what_only_the_tests_import():
    deps, dev = declared()
    helpers = {p.stem for p in (REPO / "tests").rglob("*.py")}
    used = distributions(third_party_modules([REPO / "tests"],
                                             {"model", "pipeline", *helpers}))
    test_only = used - deps
    assert {"undeclared": test_only - dev, "unused": dev - DEV_TOOLS - test_only} == {
        "undeclared": set(), "unused": set()}

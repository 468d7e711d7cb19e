"""The one-way rule: ``model`` (networks and what they need) imports nothing from ``pipeline``.

Every import statement counts, module-level or inside a function, absolute or relative (a
relative import is resolved against the file's package before it is judged).
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def imported_modules(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """``(line, module)`` of every import in ``source``, the file of module ``module``."""
    package = module.split(".") if is_package else module.split(".")[:-1]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found.append((node.lineno, name))
    return found


def forbidden_imports(source: str, module: str, forbidden: str = "pipeline",
                      is_package: bool = False) -> list[tuple[int, str]]:
    return [(line, name) for line, name in imported_modules(source, module, is_package)
            if name == forbidden or name.startswith(forbidden + ".")]


def package_files(package: str) -> list[tuple[Path, str, bool]]:
    """``(path, module name, is a package)`` of every .py file under ``package``."""
    out = []
    for path in sorted((REPO / package).rglob("*.py")):
        parts = list(path.relative_to(REPO).with_suffix("").parts)
        is_package = parts[-1] == "__init__"
        out.append((path, ".".join(parts[:-1] if is_package else parts), is_package))
    return out


def test_model_imports_nothing_from_pipeline():
    files = package_files("model")
    assert len(files) > 20
    edges = [f"{path.relative_to(REPO)}:{line}: {name}"
             for path, module, is_package in files
             for line, name in forbidden_imports(path.read_text(), module,
                                                 is_package=is_package)]
    assert edges == [], "model -> pipeline imports:\n" + "\n".join(edges)


def test_checker_reports_one_added_edge():
    clean = "import torch\nfrom model.qcnet.config import QCNetConfig\n"
    assert forbidden_imports(clean, "model.qcnet.network") == []
    inside = clean + "\ndef f():\n    from pipeline.shards.scenario import load_scenario\n"
    assert forbidden_imports(inside, "model.qcnet.network") == [(5, "pipeline.shards.scenario")]
    assert forbidden_imports("import pipeline.cli as cli\n", "model.qcnet.network") == [
        (1, "pipeline.cli")]
    # Relative: from model/online/predictor.py, ``...pipeline`` climbs to the top level.
    relative = "from ...pipeline.errors import InputError\nfrom ..config import X\n"
    assert forbidden_imports(relative, "model.online.predictor") == [(1, "pipeline.errors")]


def subpackage_graph(package: str) -> dict[str, set[str]]:
    """Which subpackages of ``package`` (e.g. ``pipeline.cache``) each one imports from."""
    graph: dict[str, set[str]] = {}
    for path, module, is_package in package_files(package):
        parts = module.split(".")
        if len(parts) < 3 and not (is_package and len(parts) == 2):
            continue  # a top-level module (cli.py, options.py) is no subpackage
        source = ".".join(parts[:2])
        for _, name in imported_modules(path.read_text(), module, is_package):
            target = ".".join(name.split(".")[:2])
            if target.startswith(package + ".") and target != source and \
                    (REPO / Path(*target.split("."))).is_dir():
                graph.setdefault(source, set()).add(target)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every cycle found by a depth-first walk, as a list of nodes (first repeated last)."""
    found, path = [], []

    def walk(node: str) -> None:
        if node in path:
            found.append(path[path.index(node):] + [node])
            return
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            walk(nxt)
        path.pop()

    for start in sorted(graph):
        walk(start)
    return found


def test_pipeline_subpackages_import_without_loops():
    """e.g. ensemble/ and aggregation/ once imported each other; shared pieces live below
    both (``pipeline.cache.dataset``)."""
    graph = subpackage_graph("pipeline")
    assert "pipeline.cache" in graph.get("pipeline.aggregation", set())
    assert cycles(graph) == []
    assert cycles({"a": {"b"}, "b": {"a"}}) == [["a", "b", "a"], ["b", "a", "b"]]


def test_model_subpackages_are_two_bases_and_one_method():
    """The method (``aggregation``) imports both bases (``qcnet``, ``mmtrans``); neither base
    imports the method, and no subpackage imports one that imports it."""
    graph = subpackage_graph("model")
    assert {"model.qcnet", "model.mmtrans"} <= graph["model.aggregation"]
    assert "model.aggregation" not in graph.get("model.mmtrans", set())
    assert "model.aggregation" not in graph.get("model.qcnet", set())
    assert cycles(graph) == []

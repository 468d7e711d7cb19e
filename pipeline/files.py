"""File helpers shared by stages, kept free of heavy imports (no torch, no pyarrow), so that a
stage's Dask workers import only what the stage needs."""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Callable
from pathlib import Path


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """``write(tmp)`` then rename ``tmp`` to ``path``: readers never see a partial file."""
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_copy(source: Path, target: Path) -> None:
    """Copy ``source`` to ``target`` so that readers of ``target`` never see a partial file."""
    atomic_write(target, lambda tmp: shutil.copyfile(source, tmp))


def shown_path(path: Path, root: Path | None = None) -> str:
    """``path`` as a report names it: relative to ``root`` (default the working folder) when
    inside it, so that a report written in a checkout names the repository's own file."""
    root = (root or Path.cwd()).resolve()
    resolved = path.resolve()
    return str(resolved.relative_to(root)) if resolved.is_relative_to(root) else str(resolved)

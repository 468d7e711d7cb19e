"""Digest every output of a study's work and report folders, so that two revisions' runs of
the same fixed-seed chain can be compared file by file (issue 26: "behaviour unchanged").

    PYTHONPATH=<old checkout> python -m pipeline.cli repro --profile tiny --work A/work --out A/out
    python -m pipeline.cli repro --profile tiny --work B/work --out B/out
    python tools/chain_digest.py A B

A file's digest is of its content, not its bytes where the bytes hold a path or a time:
checkpoints by their tensors, Zarr arrays by their values, Parquet by its table, JSON and
Markdown with timings and memory (keys or lines that name them) and the stages' command lines
(which the refactor spells out in full) left out, and the run's own folder written as <root>.
"""

from __future__ import annotations

import hashlib
import json
import re
import sys
from pathlib import Path

import pyarrow.parquet as pq
import torch
import zarr

VOLATILE = re.compile(r"wall|elapsed|seconds|_s$|per_s|time|started|finished|rss|memory|argv",
                      re.IGNORECASE)
#: A row of the study report's wall-time table (stage | minutes).
STAGE_MINUTES = re.compile(r"^\| [^|]+ \| [\d.]+ \|$")


def _tensors(obj, prefix: str = "") -> list[tuple[str, torch.Tensor]]:
    if isinstance(obj, torch.Tensor):
        return [(prefix, obj)]
    if isinstance(obj, dict):
        return [t for k in sorted(obj, key=str) for t in _tensors(obj[k], f"{prefix}/{k}")]
    return []


def _without_timings(obj):
    if isinstance(obj, dict):
        return {k: _without_timings(v) for k, v in obj.items() if not VOLATILE.search(str(k))}
    if isinstance(obj, list):
        return [_without_timings(v) for v in obj]
    return obj


def digest(path: Path, root: Path) -> str:
    """The content digest of one output file of the run in ``root``."""
    h = hashlib.sha256()
    if path.suffix == ".ckpt":
        state = torch.load(path, map_location="cpu", weights_only=False)
        for name, tensor in _tensors(state.get("state_dict", state)):
            h.update(name.encode())
            h.update(tensor.detach().contiguous().numpy().tobytes())
    elif path.suffix == ".parquet":
        h.update(json.dumps(pq.read_table(path).to_pylist(), default=str).encode())
    elif path.suffix == ".json":
        text = path.read_text().replace(str(root), "<root>")
        h.update(json.dumps(_without_timings(json.loads(text)), sort_keys=True).encode())
    elif path.suffix == ".md":
        text = path.read_text().replace(str(root), "<root>")
        lines = [ln for ln in text.splitlines()
                 if not VOLATILE.search(ln) and not STAGE_MINUTES.match(ln)]
        h.update("\n".join(lines).encode())
    else:
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def zarr_digests(root: Path) -> dict[str, str]:
    """One digest per array of every Zarr store under ``root``."""
    out = {}
    for store in sorted(root.rglob("*.zarr")):
        group = zarr.open_group(str(store), mode="r")
        for name, array in sorted(group.arrays()):
            out[f"{store.relative_to(root)}/{name}"] = hashlib.sha256(
                array[...].tobytes()).hexdigest()[:16]
    return out


def folder_digests(root: Path) -> dict[str, str]:
    """Every output under ``root`` (logs and figures left out), by relative path."""
    out = zarr_digests(root)
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root)
        skip = (".zarr" in str(rel) or "logs" in rel.parts or path.suffix in (".png", ".gif",
                ".csv", ".yaml", ".log") or path.name == "stages.json")
        if path.is_file() and not skip:
            out[str(rel)] = digest(path, root)
    return out


def main(argv: list[str]) -> int:
    a, b = (folder_digests(Path(p)) for p in argv[:2])
    differ = sorted(k for k in a.keys() & b.keys() if a[k] != b[k])
    only = sorted(a.keys() ^ b.keys())
    for key in differ:
        print(f"differs: {key}")
    for key in only:
        print(f"only in {'first' if key in a else 'second'}: {key}")
    print(f"chain-digest: {len(a.keys() & b.keys())} outputs compared, {len(differ)} differ, "
          f"{len(only)} in one run only")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

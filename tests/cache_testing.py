"""Helpers of the cache tests: the test base configuration, command lines, checksums.

The base is ``av2_testing.tiny_base_config``: these tests run ~150 windows.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch
import zarr
from av2_testing import tiny_base_config
from shared_fixtures import AV2_FIXTURES

from model.qcnet.checkpoint import save_base
from model.qcnet.network import QCNet
from model.variant import V50_60

REPO = Path(__file__).resolve().parents[1]
FIXTURES = AV2_FIXTURES / "val"

TEST_CONFIG = tiny_base_config(V50_60)
#: The plan of the shared caches: one scenario per part, so a killed run has parts to lose.
PLAN = ["--scenarios-per-part", "1", "--agents", "scored"]


def make_base(path: Path, seed: int) -> Path:
    torch.manual_seed(seed)
    return save_base(QCNet(TEST_CONFIG), path)


def cache_args(out: Path, ckpt: Path, shards: Path, *extra: str) -> list[str]:
    """``tempens cache-queries`` arguments for 50_60/val with the shared plan."""
    return ["cache-queries", "--variant", "50_60", "--split", "val", "--base-ckpt", str(ckpt),
            "--shards", str(shards), "--out", str(out), *PLAN, *extra]


def checksums(store: Path) -> dict[str, str]:
    """sha256 of every array's decoded values (with shape and dtype) and of every group's attrs."""
    out = {}
    for path in sorted(store.rglob("zarr.json")):
        node = zarr.open(str(path.parent), mode="r")
        key = str(path.parent.relative_to(store))
        if isinstance(node, zarr.Group):
            out[key] = hashlib.sha256(repr(sorted(node.attrs.asdict().items())).encode()
                                      ).hexdigest()
        else:
            data = np.ascontiguousarray(node[...])
            out[key] = hashlib.sha256(f"{data.dtype}{data.shape}".encode() + data.tobytes()
                                      ).hexdigest()
    return out

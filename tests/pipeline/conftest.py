"""Fixtures of the cache and ensemble tests: shards of the four AV2 fixtures, a base, built
caches (session-scoped, so the two folders share them)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from av1_testing import mmtrans_world
from cache_testing import FIXTURES, cache_args, make_base
from shared_fixtures import require

from pipeline.cli import main


@pytest.fixture(scope="module", autouse=True)
def one_thread() -> Iterator[None]:
    """In-process forwards on one thread, as the Dask workers run them: on two busy cores a
    second intra-op thread makes the base slower, not faster."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="session")
def base_ckpt(workdir) -> Path:
    return make_base(workdir / "base.ckpt", seed=0)


@pytest.fixture(scope="session")
def shards(workdir, scheduler) -> Path:
    """Shards of the four fixtures (read in place through a link to their folder)."""
    require("av2-fixtures")
    (workdir / "av2").mkdir()
    (workdir / "av2" / "val").symlink_to(FIXTURES.resolve(), target_is_directory=True)
    out = workdir / "shards"
    assert main(["shards", "--root", str(workdir / "av2"), "--out", str(out), "--splits", "val",
                 "--scheduler", scheduler]) == 0
    return out


@pytest.fixture(scope="session")
def store(workdir, base_ckpt, shards, scheduler) -> Path:
    """The float16 cache of 50_60/val, built on the cluster in one uninterrupted run."""
    assert main(cache_args(workdir / "cache16", base_ckpt, shards,
                                    "--scheduler", scheduler)) == 0
    return workdir / "cache16" / "50_60" / "val.zarr"


@pytest.fixture(scope="session")
def store32(workdir, base_ckpt, shards, scheduler) -> Path:
    """The same cache with float32 embeddings."""
    assert main(cache_args(workdir / "cache32", base_ckpt, shards, "--dtype",
                                    "float32", "--scheduler", scheduler)) == 0
    return workdir / "cache32" / "50_60" / "val.zarr"


@pytest.fixture(scope="session")
def mmtrans_base(tmp_path_factory) -> tuple[Path, Path, torch.nn.Module]:
    """Hand-made AV1 sequences (3 train, 3 val), their shards and a random mmTransformer base:
    (shards, base checkpoint, the base in eval mode)."""
    return mmtrans_world(tmp_path_factory.mktemp("av1"), train=3, val=3)


@pytest.fixture(scope="session")
def mmtrans_caches(mmtrans_base) -> Path:
    """The mmTrans base's train and val caches (float32, so reruns compare exactly); the root."""
    shards, ckpt, _ = mmtrans_base
    root = shards.parent / "cache"
    for split in ("train", "val"):
        assert main(["cache-queries", "--variant", "av1_20_30", "--split", split,
                     "--base-ckpt", str(ckpt), "--shards", str(shards), "--out", str(root),
                     "--dtype", "float32", "--workers", "1"]) == 0
    return root

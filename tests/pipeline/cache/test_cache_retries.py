"""A part that raises runs once: the stage stops naming the part and its first scenario."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest
from cache_testing import PLAN, make_base
from distributed import Client

from model.errors import StageError
from pipeline.cache import command as cache_queries


def processing(client: Client) -> list[str]:
    """Keys of the cache tasks the scheduler has ever sent to a worker, once per attempt."""

    def keys(dask_scheduler) -> list[str]:
        return [str(t[0]) for t in dask_scheduler.transition_log
                if t[2] == "processing" and str(t[0]).startswith("build_part")]

    return client.run_on_scheduler(keys)


def test_a_deterministic_error_is_not_retried(tmp_path: Path, shards: Path,
                                              scheduler: str) -> None:
    # A base of its own (no worker holds its model yet), cut short once the driver has
    # planned with it: every part then fails to load it, the same way on every attempt.
    ckpt = make_base(tmp_path / "base.ckpt", seed=7)
    parser = argparse.ArgumentParser()
    cache_queries.add_arguments(parser)
    args = parser.parse_args(["--variant", "50_60", "--split", "val", "--base-ckpt", str(ckpt),
                              "--shards", str(shards), "--out", str(tmp_path / "cache"),
                              "--limit", "2", *PLAN])
    plan = cache_queries.plan_cache(cache_queries.CacheSpec.from_args(args))
    ckpt.write_bytes(ckpt.read_bytes()[:1000])
    with Client(scheduler) as client:
        before = processing(client)
        with pytest.raises(StageError, match=r"part 0000[01] \(1 scenarios from \S+\) "
                           r"failed: CheckpointError: .*not a readable checkpoint") as err:
            cache_queries.build_caches(client, [plan])
        attempts = processing(client)[len(before):]
    assert len(attempts) == len(set(attempts)) <= 2, attempts
    first = str(err.value).split(" scenarios from ")[1].split(")")[0]
    assert first in plan.first_scenarios
    assert not plan.root.attrs["complete"]


"""Model ensembles of caches: ``cache-ensemble`` on the cluster, the aligned reader, refusals."""

from __future__ import annotations

import argparse
import shutil

import numpy as np
import pytest
import torch
import zarr
from cache_testing import PLAN, checksums, make_base

from model.checkpoint import sha256_file
from model.errors import InputError
from model.variant import V50_60
from pipeline.cache.reader import QueryCache
from pipeline.cache.store import CacheMismatchError, cache_path
from pipeline.cli import main
from pipeline.ensemble import cache_ensemble
from pipeline.ensemble.cache import MisalignedCacheError, model_mean, open_ensemble
from pipeline.ensemble.dataset import EnsembleCacheDataset
from pipeline.ensemble.members import member_cache_root, member_name

EXPECT = {"variant": "50_60", "split": "val"}


@pytest.fixture(scope="module")
def ensemble(workdir, base_ckpt, shards, scheduler):
    """Val caches of two bases, built by one ``cache-ensemble`` run: (ckpts, shas, paths)."""
    ckpts = [base_ckpt, make_base(workdir / "seed1" / "base.ckpt", seed=1)]
    root = workdir / "ens"
    assert main(["cache-ensemble", "--base-ckpts", *map(str, ckpts), "--out", str(root),
                 "--splits", "val", "--scheduler", scheduler, "--", "--variant", "50_60",
                 "--shards", str(shards), *PLAN]) == 0
    paths = [cache_path(member_cache_root(root, c), V50_60, "val") for c in ckpts]
    return ckpts, [sha256_file(c) for c in ckpts], paths


def test_each_member_gets_the_cache_cache_queries_builds(ensemble, store):
    ckpts, shas, paths = ensemble
    assert paths[1].parts[-3] == member_name(ckpts[1]) == f"seed1-{shas[1][:8]}"
    assert paths[0].parents[1] != paths[1].parents[1]
    assert checksums(paths[0]) == checksums(store)  # the same plan as the shared cache
    assert QueryCache(paths[1], {**EXPECT, "base_sha256": shas[1]}).attrs["complete"]


def test_reader_averages_the_models_per_frame(ensemble):
    _, shas, paths = ensemble
    cache = open_ensemble(paths[0], {**EXPECT, "base_sha256": shas[0]}, paths[1:], shas[1:])
    order = np.arange(len(cache))[::-1].copy()  # any order, across parts
    both = cache.read(order)
    a, b = (QueryCache(p).read(order) for p in paths)
    assert torch.equal(both.traj[:, 0], a.traj) and torch.equal(both.traj[:, 1], b.traj)
    assert torch.equal(both.pi[:, 1], b.pi)
    assert torch.equal(a.frame_mask, b.frame_mask)  # the same windows for every base
    mask = a.frame_mask
    dual = both.input("dual")
    torch.testing.assert_close(dual.mode_queries[mask],
                               (a.mode_queries[mask] + b.mode_queries[mask]) / 2)
    assert torch.equal(dual.frame_mask, mask) and not dual.mode_queries[~mask].any()
    model = both.input("model")
    assert not model.frame_mask[:, :-1].any() and model.frame_mask[:, -1].all()
    assert torch.equal(model.mode_queries[:, -1], dual.mode_queries[:, -1])
    # The control reads the primary's own latest-frame queries and no other base.
    primary_mask = both.primary.frame_mask.clone()
    latest = both.input("latest")
    assert torch.equal(latest.frame_mask, model.frame_mask)
    assert torch.equal(latest.mode_queries, a.mode_queries)
    assert torch.equal(both.primary.frame_mask, primary_mask)  # left alone
    # Everything else is the primary's batch: its scene, ground truth and baseline.
    assert both.input("temporal") is both.primary
    for batch in (dual, model, latest):
        assert torch.equal(batch.gt, a.gt) and torch.equal(batch.traj, a.traj)
        assert torch.equal(batch.inputs.x_pl, a.inputs.x_pl)
        assert batch.track_id == a.track_id


def test_model_mean_skips_frames_a_model_did_not_predict():
    queries = torch.arange(6, dtype=torch.float32).view(1, 3, 2, 1, 1)  # model r, frame m: 2r + m
    queries[0, 2, 0] = float("nan")  # model 2 did not predict frame 0: ignored, NaN or not
    mask = torch.tensor([[[True, True], [True, True], [False, True]]])
    mean, valid = model_mean(queries, mask)
    assert mean.view(-1).tolist() == [(0 + 2) / 2, (1 + 3 + 5) / 3]
    assert valid.tolist() == [[True, True]]
    mean, valid = model_mean(queries, torch.zeros_like(mask))
    assert not valid.any() and not mean.any()


def test_training_batches_carry_the_averaged_queries(ensemble):
    _, shas, paths = ensemble
    expect = {**EXPECT, "base_sha256": shas[0]}
    dataset = EnsembleCacheDataset(paths[0], 4, shuffle=True, input="dual", members=paths[1:],
                                   member_shas=shas[1:], expect=expect)
    cache = open_ensemble(paths[0], expect, paths[1:], shas[1:])
    seen = []
    for batch in dataset:
        keys = list(zip(batch.scenario_id, batch.track_id, strict=True))
        index = [cache.index[k] for k in keys]
        reference = cache.read(index).input("dual")
        torch.testing.assert_close(batch.mode_queries, reference.mode_queries)
        assert torch.equal(batch.gt, reference.gt)
        seen += index
    assert sorted(seen) == list(range(len(cache)))


def test_refuses_a_cache_of_another_base_or_a_base_twice(ensemble):
    _, shas, paths = ensemble
    expect = {**EXPECT, "base_sha256": shas[0]}
    with pytest.raises(CacheMismatchError, match=f"{paths[1]}: built from other inputs: "
                                                 "base_sha256"):
        open_ensemble(paths[0], expect, [paths[1]], [shas[0]])
    with pytest.raises(CacheMismatchError, match="already in the ensemble"):
        open_ensemble(paths[0], expect, [paths[0]], [shas[0]])


def test_refuses_misaligned_caches(ensemble, tmp_path):
    _, shas, paths = ensemble
    expect = {**EXPECT, "base_sha256": shas[0]}
    swapped = shutil.copytree(paths[1], tmp_path / "swapped.zarr")
    parts = sorted((swapped / "parts").iterdir())
    part = zarr.open_group(str(next(p for p in parts if len(zarr.open_group(
        str(p), mode="r").attrs["track_id"]) > 1)), mode="r+")
    tracks = part.attrs["track_id"]
    part.attrs["track_id"] = [tracks[1], tracks[0], *tracks[2:]]
    with pytest.raises(MisalignedCacheError, match=f"{swapped}: not aligned with the primary "
                                                   rf"cache {paths[0]}: sample \d+ is \(scenario "
                                                   rf"\S+, track {tracks[1]}\)"):
        open_ensemble(paths[0], expect, [swapped], shas[1:])

    shorter = shutil.copytree(paths[1], tmp_path / "shorter.zarr")
    root = zarr.open_group(str(shorter), mode="r+")
    attrs = root.attrs.asdict()
    root.attrs.update({"part_samples": attrs["part_samples"][:-1],
                       "num_parts": attrs["num_parts"] - 1})
    with pytest.raises(MisalignedCacheError, match=r"samples, the primary has \d+ \(first "
                                                   "unmatched: scenario"):
        open_ensemble(paths[0], expect, [shorter], shas[1:])


def test_cache_ensemble_refuses_per_member_options_and_a_base_twice(base_ckpt, tmp_path):
    parser = argparse.ArgumentParser()
    cache_ensemble.add_arguments(parser)
    twice = parser.parse_args(["--base-ckpts", str(base_ckpt), str(base_ckpt), "--",
                               "--variant", "50_60"])
    with pytest.raises(InputError, match="listed twice"):
        cache_ensemble.member_specs(twice)
    owned = parser.parse_args(["--base-ckpts", str(base_ckpt), "--", "--split", "train"])
    with pytest.raises(InputError, match="--split is set per member"):
        cache_ensemble.member_specs(owned)
    args = parser.parse_args(["--base-ckpts", str(base_ckpt), "--out", str(tmp_path),
                              "--threads-per-worker", "2", "--", "--variant", "50_60",
                              "--limit", "3"])
    [train, val] = cache_ensemble.member_specs(args)
    assert (train.split, val.split, train.limit, train.cluster.threads_per_worker) == (
        "train", "val", 3, 2)
    assert train.base_ckpt == val.base_ckpt == base_ckpt
    assert train.out == val.out == member_cache_root(tmp_path, base_ckpt)

"""What the cache holds equals what the base computes; provenance is enforced."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch
import zarr
from cache_testing import make_base

from model.metrics import displacement_metrics
from model.qcnet.batch import collate
from model.qcnet.checkpoint import load_base
from model.variant import V40_70, V50_60
from pipeline.cache.reader import QueryCache, base_outputs, expected_provenance
from pipeline.cache.store import CacheFormatError, CacheMismatchError
from pipeline.cache.writer import from_frame, to_frame
from pipeline.shards.reader import ShardStore
from pipeline.shards.windows import cut_window

V = V50_60
T, F = V.num_historical_steps, V.num_future_steps


@pytest.fixture(scope="module")
def base(base_ckpt):
    return load_base(base_ckpt)


@pytest.fixture(scope="module")
def direct(base, shards):
    """Direct base forwards, one window at a time: (scenario id, current step) -> outputs."""
    store = ShardStore(shards, "val")
    cache: dict = {}

    def forward(sid: str, step: int) -> tuple[dict, dict]:
        if (sid, step) not in cache:
            window = cut_window(store.record(store.scenario_ids.index(sid)), T, F, step)
            with torch.inference_mode():
                cache[sid, step] = window, base(collate([window]))
        return cache[sid, step]

    return forward


def rows_of(window: dict, track_ids: list[str]) -> list[int]:
    ids = [str(a) for a in window["agent__id"]]
    return [ids.index(t) for t in track_ids]


def test_provenance_matches_the_inputs(store, base_ckpt, shards):
    cache = QueryCache(store, expected_provenance(base_ckpt, shards, "val", V))
    assert cache.provenance["base_hparams"]["hidden_dim"] == 16
    assert len(cache) == zarr.open_group(str(store), mode="r").attrs["num_samples"]


@pytest.mark.parametrize("field, value", [
    ("base_sha256", "0" * 64),
    ("shard_fingerprint", "f" * 64),
    ("variant", V40_70.name),
    ("split", "train"),
])
def test_mismatch_names_the_field(store, field, value):
    with pytest.raises(CacheMismatchError, match=f"{field}: cache has"):
        QueryCache(store, {field: value})


def test_mismatch_of_checkpoint_and_hyperparameters(store, base_ckpt, shards, tmp_path):
    other = make_base(tmp_path / "other.ckpt", seed=1)
    with pytest.raises(CacheMismatchError, match="base_sha256"):
        QueryCache(store, expected_provenance(other, shards, "val", V))
    hparams = dict(QueryCache(store).provenance["base_hparams"], hidden_dim=128)
    with pytest.raises(CacheMismatchError, match="base_hparams.hidden_dim: cache has 16"):
        QueryCache(store, {"base_hparams": hparams})


@pytest.mark.parametrize("field", ["schema_version", "code_version"])
def test_mismatch_of_the_code(store, tmp_path, field):
    copy = tmp_path / "c.zarr"
    shutil.copytree(store, copy)
    root = zarr.open_group(str(copy), mode="r+")
    root.attrs[field] = "0"
    with pytest.raises(CacheMismatchError, match=field):
        QueryCache(copy)


def test_missing_foreign_incomplete(store, tmp_path):
    with pytest.raises(CacheFormatError, match="no query cache"):
        QueryCache(tmp_path / "nothing.zarr")
    zarr.open_group(str(tmp_path / "other.zarr"), mode="w")
    with pytest.raises(CacheFormatError, match="not a query cache"):
        QueryCache(tmp_path / "other.zarr")
    copy = tmp_path / "c.zarr"
    shutil.copytree(store, copy)
    zarr.open_group(str(copy), mode="r+").attrs["complete"] = False
    with pytest.raises(CacheFormatError, match="incomplete"):
        QueryCache(copy)


def test_frames_equal_direct_forwards(store, direct):
    """Every frame's queries, logits, trajectories and masks against single-window forwards."""
    cache = QueryCache(store)
    batch = cache.read(np.arange(len(cache)))
    for sid in sorted(set(batch.scenario_id))[:2]:
        mine = [i for i, s in enumerate(batch.scenario_id) if s == sid]
        tracks = [batch.track_id[i] for i in mine]
        latest, _ = direct(sid, V.latest_step)
        origin = latest["agent__position"][rows_of(latest, tracks), T - 1, :2].astype(float)
        heading = latest["agent__heading"][rows_of(latest, tracks), T - 1].astype(float)
        for f in (0, 4, V.num_frames - 1):
            window, out = direct(sid, V.frame_steps[f])
            ids = [str(a) for a in window["agent__id"]]
            present = np.array([t in ids for t in tracks])
            rows = [ids.index(t) for t in np.array(tracks)[present]]
            expect_mask = present.copy()
            expect_mask[present] = window["agent__predict_mask"][rows].any(axis=1)
            np.testing.assert_array_equal(batch.frame_mask[mine, f].numpy(), expect_mask)
            sel = np.array(mine)[present]
            np.testing.assert_allclose(batch.mode_queries[sel, f], out["mode_queries"][rows],
                                       rtol=2e-3, atol=2e-3)  # float16
            np.testing.assert_allclose(batch.pi[sel, f], out["pi"][rows], atol=1e-4)
            loc = out["loc_refine"][rows][:, :, V.horizon_slice(V.frame_steps[f])].double()
            world = from_frame(loc.numpy(), window["agent__position"][rows, T - 1, :2],
                               window["agent__heading"][rows, T - 1])
            local = to_frame(world, origin[present], heading[present])
            np.testing.assert_allclose(batch.traj[sel, f], local, atol=1e-3)
            assert not batch.traj[np.array(mine)[~present], f].any()
        gt = latest["agent__position"][rows_of(latest, tracks), T:, :2][:, V.horizon_slice(
            V.latest_step)]
        np.testing.assert_allclose(batch.gt[mine], to_frame(gt, origin, heading) * batch.gt_mask[
            mine, :, None].numpy(), atol=1e-3)


def test_decoder_rerun_reproduces_the_base(store, store32, base, direct):
    """The base decoder on a read batch (shuffled, all scenes at once) gives the base's
    latest-frame outputs: float32 to float error, float16 within its rounding."""
    for path, tol in ((store32, 1e-4), (store, 5e-3)):
        cache = QueryCache(path)
        order = np.random.default_rng(0).permutation(len(cache))
        batch = cache.read(order)
        out = base_outputs(base.decoder, batch)
        for i, (sid, track) in enumerate(zip(batch.scenario_id, batch.track_id, strict=True)):
            window, ref = direct(sid, V.latest_step)
            [row] = rows_of(window, [track])
            for key in ("loc_refine", "pi", "mode_queries"):
                np.testing.assert_allclose(out[key][i], ref[key][row], atol=tol, rtol=tol,
                                           err_msg=f"{key} of {sid}/{track}")


def test_float16_changes_no_metric(store, store32, base):
    """minADE, minFDE and miss rate of the decoder rerun from float16 and float32 caches."""
    metrics = []
    for path in (store, store32):
        batch = QueryCache(path).read(np.arange(len(QueryCache(path))))
        out = base_outputs(base.decoder, batch)
        loc = out["loc_refine"][:, :, V.horizon_slice(V.latest_step)]
        keep = batch.gt_mask.any(dim=1)
        m = displacement_metrics(loc[keep], out["pi"][keep], batch.gt[keep], batch.gt_mask[keep])
        metrics.append({k: v.mean().item() for k, v in m.items()})
    half, full = metrics
    for key in ("minADE", "minFDE"):
        assert abs(half[key] - full[key]) < 1e-3, (key, half[key], full[key])
    assert half["MR"] == full["MR"]


def test_read_any_order_and_bounds(store):
    cache = QueryCache(store)
    everything = cache.read(np.arange(len(cache)))
    pick = np.array([len(cache) - 1, 0, 3, 2])
    some = cache.read(pick)
    assert some.track_id == [everything.track_id[i] for i in pick]
    torch.testing.assert_close(some.traj, everything.traj[pick])
    torch.testing.assert_close(some.inputs.x_hist, everything.inputs.x_hist[pick])
    assert some.inputs.num_scenes == len(set(some.scenario_id))
    with pytest.raises(IndexError):
        cache.read([len(cache)])

"""``tempens cache-queries`` with an mmTransformer base on AV1 shards: the same store, plan
and resume as QCNet's, holding its proposal features in place of the mode queries."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest
import torch
from av1_testing import small_mmtrans_config
from cache_testing import checksums

from model.errors import InputError
from model.mmtrans.checkpoint import save_mmtrans
from model.mmtrans.mmtransformer import MMTransformer
from model.mmtrans.modes import mode_features
from model.qcnet.batch import collate
from model.variant import VAV1
from pipeline.cache.reader import QueryCache, expected_provenance
from pipeline.cache.store import DECODER_INPUT_FIELDS
from pipeline.cli import main
from pipeline.shards.reader import ShardStore
from pipeline.shards.windows import cut_window

CONFIG = small_mmtrans_config()
TOL = {"atol": 1e-5, "rtol": 1e-5}


@pytest.fixture
def world(mmtrans_base):
    return mmtrans_base


def build(world, out, *extra):
    shards, ckpt, _ = world
    return main(["cache-queries", "--variant", VAV1.name, "--split", "val", "--base-ckpt",
                 str(ckpt), "--shards", str(shards), "--out", str(out), "--dtype", "float32",
                 "--scenarios-per-part", "2", "--workers", "1", *extra])


def to_frame(points: torch.Tensor, origin: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """[..., 2] city points -> the frame at ``origin`` [2] facing ``theta``."""
    cos, sin = torch.cos(theta), torch.sin(theta)
    d = points - origin
    return torch.stack([cos * d[..., 0] + sin * d[..., 1], -sin * d[..., 0] + cos * d[..., 1]],
                       dim=-1)


def test_the_cache_holds_the_proposal_features_of_every_frame(world, tmp_path):
    shards, ckpt, model = world
    assert build(world, tmp_path) == 0
    cache = QueryCache(tmp_path / VAV1.name / "val.zarr",
                       expect=expected_provenance(ckpt, shards, "val", VAV1))
    assert cache.kind == "mmtrans" and not set(DECODER_INPUT_FIELDS) & set(cache.fields)
    assert cache.provenance["base_hparams"]["base"] == "mmtrans"
    batch = cache.read(np.arange(len(cache)))
    assert batch.inputs is None and len(batch.track_id) == 3  # one AGENT per sequence
    m, k = VAV1.num_frames, CONFIG.num_modes
    assert batch.mode_queries.shape == (3, m, k, CONFIG.proposal_dim)
    assert batch.traj.shape == (3, m, k, VAV1.eval_steps, 2) and bool(batch.frame_mask.all())

    store = ShardStore(shards, "val")
    t, f = VAV1.num_historical_steps, VAV1.num_future_steps
    for i, sid in enumerate(batch.scenario_id):
        record = store.record(store.scenario_ids.index(sid))
        outs = []
        for step in VAV1.frame_steps:
            window = collate([cut_window(record, t, f, step)])
            row = torch.tensor([int(np.flatnonzero(window["agent__category"] == 3)[0])])
            outs.append(mode_features(model, window, row))
        latest = outs[-1]
        # The latest step's pose (the frame of everything cached) and the one before.
        np.testing.assert_allclose(batch.pos_hist[i, -1], latest.origin[0], **TOL)
        np.testing.assert_allclose(batch.head_hist[i, -1], latest.theta[0], **TOL)
        assert batch.pos_hist.shape[1] == 2 and bool(batch.mask_hist[i].all())
        np.testing.assert_allclose(batch.mode_queries[i], torch.stack(
            [o.features[0] for o in outs]), **TOL)
        np.testing.assert_allclose(batch.pi[i], torch.stack([o.logits[0] for o in outs]), **TOL)
        for frame, (out, step) in enumerate(zip(outs, VAV1.frame_steps, strict=True)):
            # In float64: city coordinates of ~3 km keep only ~0.2 mm in float32.
            theta = out.theta[0].double()
            cos, sin = torch.cos(theta), torch.sin(theta)
            local = out.trajectories[0][:, VAV1.horizon_slice(step)].double()
            world_xy = torch.stack([cos * local[..., 0] - sin * local[..., 1],
                                    sin * local[..., 0] + cos * local[..., 1]], -1)
            expected = to_frame(world_xy + out.origin[0].double(), latest.origin[0].double(),
                                latest.theta[0].double())
            np.testing.assert_allclose(batch.traj[i, frame], expected.float(), **TOL)
        # The ground truth: the latest window's future on the evaluation interval, in its frame.
        future = torch.from_numpy(record.position[record.focal_index]).double()
        steps = VAV1.latest_step + 1 + np.arange(f)[VAV1.horizon_slice(VAV1.latest_step)]
        gt = to_frame(future[steps], latest.origin[0].double(), latest.theta[0].double())
        np.testing.assert_allclose(batch.gt[i], gt.float(), atol=1e-4)


def test_the_base_head_reproduces_the_cached_latest_frame(world, tmp_path):
    """What the control decoder starts from: the head on the cached features is the base."""
    _, _, model = world
    assert build(world, tmp_path) == 0
    batch = QueryCache(tmp_path / VAV1.name / "val.zarr").read([0, 1, 2])
    with torch.no_grad():
        traj, logits = model.head(batch.mode_queries[:, -1])
    horizon = VAV1.horizon_slice(VAV1.latest_step)
    np.testing.assert_allclose(traj[:, :, horizon], batch.traj[:, -1], **TOL)
    np.testing.assert_allclose(logits, batch.pi[:, -1], **TOL)


def test_a_lost_part_is_rebuilt_to_the_same_bytes(world, tmp_path):
    assert build(world, tmp_path / "a") == 0
    assert build(world, tmp_path / "b") == 0
    store = tmp_path / "b" / VAV1.name / "val.zarr"
    first = checksums(store)
    shutil.rmtree(store / "parts" / "00001")
    assert build(world, tmp_path / "b") == 0
    assert checksums(store) == first == checksums(tmp_path / "a" / VAV1.name / "val.zarr")


def test_the_plain_build_is_refused_for_mmtrans(world, tmp_path):
    with pytest.raises(InputError, match="--build plain: .* is an mmtrans base"):
        build(world, tmp_path, "--build", "plain")


def test_a_base_of_other_steps_is_refused_before_any_work(world, tmp_path):
    shards, _, _ = world
    config = dataclasses.replace(CONFIG, history_steps=10)
    other = save_mmtrans(MMTransformer(config), torch.zeros(6, 2), tmp_path / "other.ckpt")
    with pytest.raises(InputError, match="observes 10 steps .* needs 20"):
        main(["cache-queries", "--variant", VAV1.name, "--split", "val", "--base-ckpt",
              str(other), "--shards", str(shards), "--out", str(tmp_path / "c"),
              "--workers", "1"])
    assert not (tmp_path / "c").exists()

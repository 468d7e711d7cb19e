"""The shared build (each agent-step once for a scenario's M frames) against the plain one
(the whole base on every window): the same stored tensors, interchangeable caches."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from cache_testing import TEST_CONFIG, cache_args

from model.qcnet.batch import collate
from model.qcnet.checkpoint import save_base
from model.qcnet.config import QCNetConfig
from model.qcnet.frames import encode_frames, restart_steps, union_window
from model.qcnet.network import QCNet
from model.variant import V40_70, V50_60, Variant, get_variant
from pipeline.cache.reader import QueryCache, expected_provenance
from pipeline.cli import main
from pipeline.shards.reader import ShardStore
from pipeline.shards.windows import cut_window

#: The parity suite's tolerance.
TOL = {"atol": 1e-4, "rtol": 1e-4}


def restarting(variant: Variant) -> QCNetConfig:
    """The test base with a receptive field that reaches a window's first step (as the
    ``full`` configurations' does), so later frames re-encode their first steps."""
    config = dataclasses.replace(TEST_CONFIG, num_historical_steps=variant.num_historical_steps,
                                 num_future_steps=variant.num_future_steps,
                                 num_recurrent_steps=variant.num_recurrent_steps,
                                 num_agent_layers=2, time_span=20)
    assert config.first_encoded_step == 0 and len(restart_steps(config)) > 0
    return config


def frame_windows(store: ShardStore, index: int, variant: Variant) -> list[dict]:
    record = store.record(index)
    return [cut_window(record, variant.num_historical_steps, variant.num_future_steps, c)
            for c in variant.frame_steps]


def assert_same_stores(a: Path, b: Path) -> None:
    """Every array of every part equal (floats to the parity tolerance), the same attrs
    apart from the build."""
    root_a, root_b = (zarr.open_group(str(p), mode="r") for p in (a, b))
    attrs_a, attrs_b = root_a.attrs.asdict(), root_b.attrs.asdict()
    assert attrs_a.pop("build") != attrs_b.pop("build")
    assert attrs_a == attrs_b
    parts = sorted(p.name for p in (a / "parts").iterdir() if p.is_dir())
    assert parts == sorted(p.name for p in (b / "parts").iterdir() if p.is_dir()) and parts
    for part in parts:
        group_a, group_b = root_a["parts"][part], root_b["parts"][part]
        assert group_a.attrs.asdict() == group_b.attrs.asdict()
        assert sorted(group_a.array_keys()) == sorted(group_b.array_keys())
        for key in group_a.array_keys():
            x, y = group_a[key][...], group_b[key][...]
            assert x.dtype == y.dtype and x.shape == y.shape, key
            if np.issubdtype(x.dtype, np.floating):
                np.testing.assert_allclose(x, y, err_msg=f"{part}/{key}", **TOL)
            else:
                np.testing.assert_array_equal(x, y, err_msg=f"{part}/{key}")


def test_the_union_window_is_the_scenario_cut_over_all_frames(shards):
    store = ShardStore(shards, "val")
    for index in range(len(store)):
        windows = frame_windows(store, index, V50_60)
        union = union_window(windows, V50_60.num_historical_steps)
        steps = V50_60.num_historical_steps + V50_60.num_frames - 1
        cut = cut_window(store.record(index), steps, 0, V50_60.latest_step)
        order = {str(track): r for r, track in enumerate(cut["agent__id"])}
        rows = np.array([order[str(track)] for track in union["agent__id"]])
        assert sorted(rows.tolist()) == list(range(len(rows)))
        np.testing.assert_array_equal(union["agent__valid_mask"], cut["agent__valid_mask"][rows])
        valid = union["agent__valid_mask"]
        for key in ("agent__position", "agent__heading", "agent__velocity"):
            np.testing.assert_array_equal(union[key][valid], cut[key][rows][valid])
        np.testing.assert_array_equal(union["agent__type"], cut["agent__type"][rows])


@pytest.mark.parametrize("variant", [V50_60, V40_70], ids=lambda v: v.name)
@pytest.mark.parametrize("restart", [False, True], ids=["small-reach", "full-reach"])
def test_shared_encoding_equals_each_window_alone(shards, variant, restart):
    """On every real fixture: what the decoder reads of the scene encoding (the map, each
    window's last t2m agent-steps) equals the encoder run on each window."""
    torch.manual_seed(0)
    config = restarting(variant) if restart else dataclasses.replace(
        TEST_CONFIG, num_historical_steps=variant.num_historical_steps,
        num_future_steps=variant.num_future_steps,
        num_recurrent_steps=variant.num_recurrent_steps)
    assert bool(len(restart_steps(config))) is restart
    model = QCNet(config).eval()
    store = ShardStore(shards, "val")
    hist = slice(config.num_historical_steps - config.t2m_steps, config.num_historical_steps)
    for index in range(len(store)):
        windows = frame_windows(store, index, variant)
        with torch.inference_mode():
            expected = model.encoder(collate(windows))
            _, scene = encode_frames(model, windows)
        torch.testing.assert_close(scene["x_pl"], expected["x_pl"], **TOL)
        torch.testing.assert_close(scene["x_a"][:, hist], expected["x_a"][:, hist], **TOL)


@pytest.mark.parametrize("variant", [V50_60, V40_70], ids=lambda v: v.name)
def test_shared_and_plain_caches_hold_the_same_tensors(workdir, shards, scheduler, variant,
                                                       tmp_path):
    """Both builds of a base that re-encodes window starts, float32: the same parts, and
    either opens as the cache of that base."""
    torch.manual_seed(1)
    ckpt = save_base(QCNet(restarting(variant)), tmp_path / "base.ckpt")
    stores = {}
    for build in ("shared", "plain"):
        args = cache_args(tmp_path / build, ckpt, shards, "--dtype", "float32", "--build",
                          build, "--scheduler", scheduler)
        args[args.index("--variant") + 1] = variant.name
        assert main(args) == 0
        stores[build] = tmp_path / build / variant.name / "val.zarr"
        QueryCache(stores[build], expected_provenance(ckpt, shards, "val", variant))
    assert_same_stores(stores["shared"], stores["plain"])


def test_the_default_build_is_shared_and_matches_plain(store32, workdir, base_ckpt, shards,
                                                       scheduler):
    """The suite's float32 cache (built the default way) against a plain build of it."""
    assert zarr.open_group(str(store32), mode="r").attrs["build"] == "shared"
    out = workdir / "cache32-plain"
    assert main(cache_args(out, base_ckpt, shards, "--dtype", "float32", "--build", "plain",
                           "--scheduler", scheduler)) == 0
    assert_same_stores(store32, out / "50_60" / "val.zarr")


def test_a_lagged_cache_holds_the_frames_one_step_earlier(store32, workdir, base_ckpt, shards,
                                                          scheduler):
    """``--variant 50_60-lag1``: frames 49..58, their tensors the standard cache's frames
    50..58 where they overlap, and the latest scene one step back."""
    out = workdir / "cache32-lag1"
    args = cache_args(out, base_ckpt, shards, "--dtype", "float32", "--scheduler", scheduler)
    args[args.index("--variant") + 1] = "50_60-lag1"
    assert main(args) == 0
    lagged = get_variant("50_60-lag1")
    assert lagged.frame_steps == tuple(range(49, 59))
    now = QueryCache(store32, expected_provenance(base_ckpt, shards, "val", V50_60))
    back = QueryCache(out / "50_60-lag1" / "val.zarr",
                      expected_provenance(base_ckpt, shards, "val", lagged))
    assert len(now) == len(back)
    a, b = now.read(np.arange(len(now))), back.read(np.arange(len(back)))
    assert a.track_id == b.track_id
    # The same windows give the same mode queries (frame-invariant), one frame apart.
    torch.testing.assert_close(b.mode_queries[:, 1:], a.mode_queries[:, :-1], **TOL)
    # The history ends one step earlier; the horizon starts one step earlier.
    torch.testing.assert_close(b.inputs.pos_hist[:, 1:], a.inputs.pos_hist[:, :-1], **TOL)
    assert b.gt.shape[1] == a.gt.shape[1] + 1

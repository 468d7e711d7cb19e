"""``tempens train-agg`` on an mmTransformer base's cache: the same stage, its own decoder."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from model.aggregation.card import DecoderCard
from model.aggregation.checkpoint import (
    build_aggregation,
    init_from_base,
    load_aggregation,
    read_base_decoder,
)
from model.aggregation.proposal import ProposalAggregation
from model.checkpoint import sha256_file
from model.errors import InputError
from model.variant import VAV1
from pipeline.cache.reader import QueryCache
from pipeline.cli import main

TOL = {"atol": 1e-5, "rtol": 1e-5}


@pytest.fixture
def world(mmtrans_base, mmtrans_caches):
    _, ckpt, model = mmtrans_base
    return mmtrans_caches.parent, ckpt, model


def agg_args(world, out, *extra):
    root, ckpt, _ = world
    return ["train-agg", "--variant", VAV1.name, "--cache", str(root / "cache"), "--base-ckpt",
            str(ckpt), "--out", str(out), "--epochs", "1", "--batch-size", "2",
            "--accelerator", "cpu", "--devices", "1", *extra]


def card(world, agg: str) -> DecoderCard:
    _, ckpt, _ = world
    base, _ = read_base_decoder(ckpt)
    return DecoderCard(agg, VAV1.name, base.hparams, "a" * 64, "c" * 64, "v" * 64)


def test_the_decoder_starts_from_the_base_head(world):
    """Fed the latest frame alone (the control), the untrained decoder is the base."""
    root, ckpt, _ = world
    batch = QueryCache(root / "cache" / VAV1.name / "val.zarr").read([0, 1])
    net = build_aggregation(card(world, "add"))
    assert isinstance(net, ProposalAggregation)
    init_from_base(net, read_base_decoder(ckpt)[1])
    latest = batch.frame_mask.clone()
    latest[:, :-1] = False
    with torch.no_grad():
        out = net(dataclasses.replace(batch, frame_mask=latest))
        summed = net(batch)
    np.testing.assert_allclose(out["loc_refine"], batch.traj[:, -1], **TOL)
    np.testing.assert_allclose(out["pi"], batch.pi[:, -1], **TOL)
    assert not torch.allclose(summed["loc_refine"], out["loc_refine"], atol=1e-3)


def test_the_region_loss_goes_down_on_cached_features(world):
    root, ckpt, _ = world
    batch = QueryCache(root / "cache" / VAV1.name / "train.zarr").read([0, 1, 2])
    net = build_aggregation(card(world, "mean"))
    init_from_base(net, read_base_decoder(ckpt)[1])
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    losses = []
    for _ in range(30):
        loss = net.loss(net(batch), batch.gt, batch.gt_mask)["total"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss))
    assert losses[-1] < 0.5 * losses[0]


@pytest.mark.parametrize("agg,extra", [("add", ()), ("add", ("--input", "latest"))])
def test_train_agg_writes_a_decoder_of_the_mmtrans_base(world, tmp_path, agg, extra):
    _, ckpt, _ = world
    out = tmp_path / "run"
    assert main(agg_args(world, out, "--agg", agg, *extra)) == 0
    decoder, saved = load_aggregation(out / "agg.ckpt", expect_base_sha=sha256_file(ckpt))
    assert isinstance(decoder, ProposalAggregation) and decoder.agg == agg
    assert saved.input == ("latest" if extra else "temporal")
    assert saved.base.kind == "mmtrans"
    assert torch.equal(decoder.regions, saved.base.regions)


@pytest.mark.parametrize("extra,message", [
    (("--agg", "cross_attn"), "runs its --agg add or mean"),
    (("--input", "model", "--ensemble-base-ckpts", "x.ckpt"), "with --input temporal or latest"),
])
def test_qcnet_only_options_are_refused_for_mmtrans(world, tmp_path, extra, message):
    with pytest.raises(InputError, match=message):
        main(agg_args(world, tmp_path / "run", *extra))

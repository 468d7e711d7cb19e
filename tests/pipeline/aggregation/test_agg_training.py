"""Training from cached tensors only: no encoder, provenance, the loss goes down."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from model.aggregation.card import DecoderCard, ProvenanceError
from model.aggregation.checkpoint import load_aggregation, read_base_decoder
from model.aggregation.losses import aggregation_loss
from model.checkpoint import sha256_file
from model.qcnet.checkpoint import save_base
from model.qcnet.modules import encoder as encoder_module
from pipeline.aggregation.command import fit
from pipeline.aggregation.module import AggregationModule, CacheDataModule
from pipeline.cache.dataset import RankedCacheDataset
from pipeline.cache.reader import take
from pipeline.train.module import Optimiser, parameter_groups

TRAINER = {"accelerator": "cpu", "devices": 1, "enable_progress_bar": False,
           "enable_model_summary": False, "num_sanity_val_steps": 0}


def card_for(base, agg: str, sha: str) -> DecoderCard:
    return DecoderCard(agg, "50_60", base.config.to_hparams(), sha, "c" * 64, "v" * 64)


OPTIM = Optimiser(lr=2.5e-4, weight_decay=1e-4, epochs=8)


def first_samples(batch, count: int):
    """The first ``count`` samples of a cache batch (its scenes' rows stay: a valid batch)."""
    return take(batch, list(range(count)))


def forbid_encoder(monkeypatch) -> None:
    def refuse(*args, **kwargs):
        raise AssertionError("the base encoder must not be built or run while training")

    monkeypatch.setattr(encoder_module.QCNetEncoder, "__init__", refuse)
    monkeypatch.setattr(encoder_module.QCNetEncoder, "forward", refuse)


@pytest.mark.parametrize("agg", ["add", "cross_attn"])
def test_trains_without_the_encoder(agg, base, cache_batch, tmp_path, monkeypatch):
    base_ckpt = save_base(base, tmp_path / "base.ckpt")
    sha = sha256_file(base_ckpt)
    forbid_encoder(monkeypatch)
    _, state = read_base_decoder(base_ckpt)
    data = CacheDataModule([cache_batch], [cache_batch])
    out = tmp_path / "run"
    metrics = fit(card_for(base, agg, sha), OPTIM, state, data, out, max_steps=2, **TRAINER)
    assert {"val_minFDE", "val_single_minFDE", "val_loss"} <= set(metrics)
    decoder, card = load_aggregation(out / "agg.ckpt", expect_base_sha=sha)
    assert card.agg == agg and card.cache_fingerprint == "c" * 64
    assert (out / "checkpoints" / "last.ckpt").exists()
    assert list((out / "logs").glob("version_*/metrics.csv"))

    # A fresh start over a stopped run's folder trains among none of its epoch files.
    stale = out / "checkpoints" / "epoch=7-val_minFDE=0.001.ckpt"
    stale.write_bytes(b"a stopped run's")
    fit(card_for(base, agg, sha), OPTIM, state, data, out, max_steps=2, **TRAINER)
    assert not stale.exists() and (out / "checkpoints" / "last.ckpt").exists()
    assert json.loads((out / "metrics.json").read_text())["val_minFDE"] >= 0

    # Resuming the run against another base is refused before anything is trained.
    with pytest.raises(ProvenanceError, match="base_sha256"):
        fit(card_for(base, agg, "b" * 64), OPTIM, state, data, out, resume=True, max_steps=4,
            **TRAINER)


def test_short_training_overfits_a_few_samples(base, cache_batch):
    torch.manual_seed(0)
    module = AggregationModule({**card_for(base, "add", "a" * 64).to_hparams(),
                                **dataclasses.replace(OPTIM, lr=2e-3).to_hparams()})
    module.net.load_state_dict(base.decoder.state_dict(), strict=False)
    batch = first_samples(cache_batch, 12)
    [optimizer], _ = module.configure_optimizers()

    def loss() -> float:
        module.eval()
        with torch.no_grad():
            return aggregation_loss(module(batch), batch.gt, batch.gt_mask)["total"].item()

    before = loss()
    for _ in range(25):
        module.train()
        optimizer.zero_grad()
        aggregation_loss(module(batch), batch.gt, batch.gt_mask)["total"].backward()
        optimizer.step()
    assert loss() < 0.8 * before


def test_ranked_dataset_deals_equal_disjoint_shares():
    """Two ranks x two workers get disjoint blocks and the same number of batches."""
    def dataset(rank: int) -> RankedCacheDataset:
        ds = RankedCacheDataset.__new__(RankedCacheDataset)
        blocks = [(0, s, min(s + 8, 50)) for s in range(0, 50, 8)] + [(1, 0, 5)]
        vars(ds).update(_blocks=blocks, shuffle=True, seed=3, epoch=1, batch_size=4,
                        num_workers=2, equalize=True, max_batches=None, rank=rank, world_size=2)
        return ds

    ranks = [dataset(0), dataset(1)]
    streams = [set(d.worker_blocks(w, 2)) for d in ranks for w in range(2)]
    assert sum(map(len, streams)) == len(set().union(*streams)) == 8
    assert len(ranks[0]) == len(ranks[1]) > 0
    for w in range(2):
        assert ranks[0].worker_batches(w, 2) == ranks[1].worker_batches(w, 2)
    ranks[0].max_batches = 3
    assert len(ranks[0]) == 4  # ceil(3 / 2 workers) each


def test_optimizer_groups_are_in_module_order(make_decoder):
    """A resumed optimizer state is matched by position: the order must not depend on id()."""
    decoder = make_decoder("cross_attn")
    position = {id(p): i for i, p in enumerate(decoder.parameters())}
    groups = parameter_groups(decoder, 1e-4)
    assert [g["weight_decay"] for g in groups] == [1e-4, 0.0]
    for group in groups:
        indices = [position[id(p)] for p in group["params"]]
        assert indices == sorted(indices)
    assert sum(len(g["params"]) for g in groups) == len(position)


def test_the_start_figures_leave_the_training_as_it_was(base, cache_batch, tmp_path,
                                                        monkeypatch):
    """``val_*_start`` is measured on a copy with the random state put back: the decoder
    trained is the one trained without it."""
    base_ckpt = save_base(base, tmp_path / "base.ckpt")
    sha = sha256_file(base_ckpt)
    _, state = read_base_decoder(base_ckpt)
    card = dataclasses.replace(card_for(base, "add", sha), input="latest")
    data = CacheDataModule([cache_batch], [cache_batch], seed=3)

    def weights(out):
        return load_aggregation(out / "agg.ckpt", expect_base_sha=sha)[0].state_dict()

    torch.manual_seed(0)
    metrics = fit(card, OPTIM, state, data, tmp_path / "with", max_steps=3, **TRAINER)
    assert metrics["val_minFDE_start"] > 0 and "val_single_minFDE_start" not in metrics
    import pipeline.aggregation.command as command

    monkeypatch.setattr(command, "start_metrics", lambda *args: {})
    torch.manual_seed(0)
    assert "val_minFDE_start" not in fit(card, OPTIM, state, data, tmp_path / "without",
                                         max_steps=3, **TRAINER)
    with_start, without = weights(tmp_path / "with"), weights(tmp_path / "without")
    assert all(torch.equal(with_start[k], without[k]) for k in without)

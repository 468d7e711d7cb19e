"""Saving and loading trained decoders; the base decoder weights they start from."""

from __future__ import annotations

import pytest
import torch

from model.aggregation.card import ProvenanceError
from model.aggregation.checkpoint import load_aggregation, read_base_decoder, save_aggregation
from model.checkpoint import CheckpointError
from model.qcnet.checkpoint import save_base

PROVENANCE = {"variant": "50_60", "base_sha256": "a" * 64, "cache_fingerprint": "c" * 64,
              "val_cache_fingerprint": "v" * 64}


def test_round_trip(make_decoder, cache_batch, tmp_path):
    decoder = make_decoder("cross_attn")
    path = save_aggregation(decoder, tmp_path / "agg.ckpt", PROVENANCE)
    loaded, card = load_aggregation(path, expect_base_sha="a" * 64,
                                    expect_cache_fingerprint="c" * 64)
    assert card.agg == "cross_attn" and not loaded.training
    with torch.no_grad():
        a, b = decoder(cache_batch), loaded(cache_batch)
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_refuses_another_base_or_cache(make_decoder, tmp_path):
    path = save_aggregation(make_decoder("add"), tmp_path / "agg.ckpt", PROVENANCE)
    with pytest.raises(ProvenanceError, match="base_sha256") as err:
        load_aggregation(path, expect_base_sha="b" * 64)
    assert isinstance(err.value, ValueError)
    with pytest.raises(ProvenanceError, match="cache_fingerprint"):
        load_aggregation(path, expect_cache_fingerprint="d" * 64)


def test_provenance_is_required(make_decoder, tmp_path):
    with pytest.raises(ValueError, match="cache_fingerprint"):
        save_aggregation(make_decoder("add"), tmp_path / "agg.ckpt",
                         {k: v for k, v in PROVENANCE.items() if k != "cache_fingerprint"})


def test_reads_the_base_decoder(base, tmp_path):
    path = save_base(base, tmp_path / "base.ckpt")
    info, state = read_base_decoder(path)
    assert info.kind == "qcnet" and info.config == base.config
    reference = base.decoder.state_dict()
    assert state.keys() == reference.keys()
    assert all(torch.equal(state[k], reference[k]) for k in state)

    broken = torch.load(path, weights_only=True)
    del broken["state_dict"]["decoder.to_pi.mlp.0.weight"]
    torch.save(broken, tmp_path / "broken.ckpt")
    with pytest.raises(CheckpointError, match="to_pi"):
        read_base_decoder(tmp_path / "broken.ckpt")

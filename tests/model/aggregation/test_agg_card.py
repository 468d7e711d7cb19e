"""A decoder's card: read once from any version of its checkpoint, and every check on it."""

from __future__ import annotations

import dataclasses

import pytest

from model.aggregation.card import CARD_VERSION, DecoderCard, ProvenanceError
from model.checkpoint import BaseMismatchError, CheckpointError
from model.variant import V40_70, V50_60

#: What a decoder saved before the card existed recorded (the paper's refine-only one).
OLDEST = {"agg": "add", "variant": "50_60", "base_sha256": "a" * 64,
          "cache_fingerprint": "c" * 64, "val_cache_fingerprint": "v" * 64,
          "lr": 2.5e-4, "T_max": 8}


@pytest.fixture
def oldest(base) -> dict:
    return {**OLDEST, "base_hparams": base.config.to_hparams()}


def test_an_unversioned_checkpoint_reads_with_its_eras_defaults(oldest):
    card = DecoderCard.from_hparams(oldest, "old.ckpt")
    assert (card.input, card.agg_init, card.inject, card.frame_dropout) == (
        "temporal", "zero", "refine", 0.0)
    assert (card.select_split, card.select_agents, card.seed, card.ensemble) == (
        "val", "focal", None, ())
    assert card.select_shard_fingerprint is None and card.card_version == CARD_VERSION
    # A recorded None (an older train-agg wrote "seed": None) is the default, not a value.
    assert DecoderCard.from_hparams({**oldest, "seed": None}, "old.ckpt").seed is None


def test_round_trip_keeps_every_field(oldest):
    card = dataclasses.replace(
        DecoderCard.from_hparams(oldest, "x"), input="dual", inject="propose",
        frame_dropout=0.5, select_split="select", select_agents="cached", seed=7,
        select_shard_fingerprint="s" * 64,
        ensemble=({"name": "b", "base_sha256": "b" * 64, "cache_fingerprint": "d" * 64,
                   "val_cache_fingerprint": "e" * 64},))
    again = DecoderCard.from_hparams(card.to_hparams(), "x")
    assert again == card
    assert card.to_hparams()["card_version"] == CARD_VERSION
    assert card.base.kind == "qcnet"


@pytest.mark.parametrize("change,message", [
    ({"card_version": CARD_VERSION + 1}, "newer than this code"),
    ({"input": "sideways"}, "unknown input 'sideways'"),
])
def test_refuses_what_it_cannot_read(oldest, change, message):
    with pytest.raises(CheckpointError, match=message):
        DecoderCard.from_hparams({**oldest, **change}, "bad.ckpt")


def test_refuses_a_checkpoint_that_is_no_decoder(oldest):
    with pytest.raises(CheckpointError, match="bad.ckpt: not an aggregation decoder.*"
                                              "cache_fingerprint"):
        DecoderCard.from_hparams({k: v for k, v in oldest.items()
                                  if k != "cache_fingerprint"}, "bad.ckpt")


def test_provenance_checks_name_the_field(oldest):
    card = DecoderCard.from_hparams(oldest, "x")
    card.check_provenance("agg.ckpt", "a" * 64, "c" * 64, "temporal")
    card.check_provenance("agg.ckpt")  # nothing expected, nothing checked
    for expect, field in ((("b" * 64,), "base_sha256"), ((None, "d" * 64), "cache_fingerprint"),
                          ((None, None, "latest"), "input")):
        with pytest.raises(ProvenanceError, match=f"agg.ckpt: {field} is"):
            card.check_provenance("agg.ckpt", *expect)


def test_variant_and_resume_checks(oldest):
    card = DecoderCard.from_hparams(oldest, "x")
    card.check_variant(V50_60, "agg.ckpt")
    with pytest.raises(BaseMismatchError, match="trained for variant 50_60"):
        card.check_variant(V40_70, "agg.ckpt")
    card.check_resumes(card, "last.ckpt")
    with pytest.raises(ProvenanceError, match="last.ckpt: cache_fingerprint"):
        card.check_resumes(dataclasses.replace(card, cache_fingerprint="d" * 64), "last.ckpt")
    with pytest.raises(ProvenanceError, match="another set of bases"):
        card.check_resumes(dataclasses.replace(
            card, ensemble=({"base_sha256": "b" * 64},)), "last.ckpt")

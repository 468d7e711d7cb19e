"""Aggregation-decoder checkpoints, and the base decoder weights they start from.

A trained decoder is saved as ``{"state_dict", "hyper_parameters"}`` like the base, the
hyperparameters being its ``DecoderCard`` (``model.aggregation.card``): the aggregation, the
base configuration and the provenance (the base checkpoint's sha256 and the fingerprints of
the caches it was trained and selected on, and for an ensemble decoder its other members). A
decoder only makes sense on the mode queries of the base it was trained with, so loading with
``expect_base_sha`` refuses any other base.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from torch import Tensor, nn

from model.aggregation.card import DecoderCard
from model.aggregation.decoder import AggregationDecoder
from model.aggregation.proposal import ProposalAggregation
from model.base import MMTRANS
from model.bases import BaseCard
from model.checkpoint import (
    CheckpointError,
    check_state_dict,
    checkpoint_kind,
    load_strict,
    read_checkpoint,
    write_checkpoint,
)
from model.mmtrans.proposal_head import ProposalHead
from model.qcnet.modules.decoder import QCNetDecoder
from model.variant import get_variant

_PREFIX = "decoder."


def read_base_decoder(path: str | os.PathLike) -> tuple[BaseCard, dict[str, Tensor]]:
    """A base checkpoint's info and the weights its aggregation decoder starts from (QCNet:
    its decoder's; mmTrans: its proposal head's, as ``head.*``); its encoder is never built.

    Raises ``CheckpointError`` if those weights do not match the configuration.
    """
    ckpt = read_checkpoint(path, trusted=False)
    checkpoint_kind(ckpt, path)
    info = BaseCard.from_hparams(dict(ckpt["hyper_parameters"]), path)
    if info.kind == MMTRANS:
        state = {k: v for k, v in ckpt["state_dict"].items() if k.startswith("head.")}
        module: nn.Module = ProposalHead(info.config)
        check = {k.removeprefix("head."): v for k, v in state.items()}
    else:
        state = {k.removeprefix(_PREFIX): v for k, v in ckpt["state_dict"].items()
                 if k.startswith(_PREFIX)}
        module, check = QCNetDecoder(info.config), state
    try:
        check_state_dict(module, check)
    except CheckpointError as err:
        raise CheckpointError(f"{path}: decoder weights: {err}") from None
    return info, state


def build_aggregation(card: DecoderCard) -> nn.Module:
    """The untrained decoder ``card`` describes, for the base kind it names."""
    variant = get_variant(card.variant)
    horizon = variant.horizon_slice(variant.latest_step)
    base = card.base
    if base.kind == MMTRANS:
        return ProposalAggregation(base.config, card.agg, horizon, base.regions)
    return AggregationDecoder(base.config, card.agg, horizon, zero_init=card.agg_init == "zero",
                              inject=card.inject, frame_dropout=card.frame_dropout)


def init_from_base(decoder: nn.Module, base_state: Mapping[str, Tensor]) -> None:
    """Copy the base decoder's weights into every shared parameter of ``decoder``.

    Only the aggregation's own modules (``agg_*``) may be left at their initialisation.
    """
    result = decoder.load_state_dict(base_state, strict=False)
    missing = [k for k in result.missing_keys if not k.startswith("agg_")]
    if missing or result.unexpected_keys:
        raise CheckpointError(f"base decoder does not fit: missing {missing[:5]}, "
                              f"unexpected {result.unexpected_keys[:5]}")


def save_aggregation(decoder: AggregationDecoder | ProposalAggregation, path: str | os.PathLike,
                     card: DecoderCard | Mapping[str, Any]) -> Path:
    """Write a trained decoder with its card, atomically. A mapping is the card's provenance
    (variant, base_sha256, the two cache fingerprints, and any optional field); the decoder
    gives its aggregation and base. ``CheckpointError`` if the card does not describe it."""
    if not isinstance(card, DecoderCard):
        card = DecoderCard.from_hparams(
            {"agg": decoder.agg, "base_hparams": decoder.base_hparams,
             "inject": getattr(decoder, "inject", "refine"),
             "frame_dropout": getattr(decoder, "frame_dropout", 0.0), **card}, "provenance")
    built = (decoder.agg, getattr(decoder, "inject", "refine"),
             getattr(decoder, "frame_dropout", 0.0))
    if built != (card.agg, card.inject, card.frame_dropout):
        raise CheckpointError(f"{path}: the card describes another decoder than the one saved")
    return write_checkpoint(decoder, card.to_hparams(), path)


def load_aggregation(path: str | os.PathLike, expect_base_sha: str | None = None,
                     expect_cache_fingerprint: str | None = None
                     ) -> tuple[AggregationDecoder | ProposalAggregation, DecoderCard]:
    """Load a trained decoder (eval mode, CPU) and its card, strictly.

    Raises ``ProvenanceError`` if it was trained with another base checkpoint or cache than
    expected, ``CheckpointError`` if the file does not hold such a decoder.
    """
    ckpt = read_checkpoint(path, trusted=False)
    if not isinstance(ckpt, Mapping) or not {"state_dict", "hyper_parameters"} <= set(ckpt):
        raise CheckpointError(f"{path}: expected a dict with state_dict and hyper_parameters")
    card = DecoderCard.from_hparams(ckpt["hyper_parameters"], path)
    card.check_provenance(path, expect_base_sha, expect_cache_fingerprint)
    decoder = build_aggregation(card)
    load_strict(decoder, ckpt["state_dict"], path)
    return decoder.eval(), card

"""What the stages see of a frozen base, whatever its kind (QCNet or mmTransformer).

A stage reads a base checkpoint through ``base_card`` (its kind, its architecture's
hyperparameters as a cache's provenance records them, and the shapes it produces) and runs
it through the kind's own code: QCNet's encoder and decoder (``model.qcnet.network``), mmTrans's
scenes and proposals (``model.mmtrans.modes``). Only the kind's checkpoint format, its
mode features and its decoder differ; the shards, the cache's store, the aggregation's
training loop and the evaluation are shared.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch

from model.base import MMTRANS, QCNET
from model.checkpoint import BaseMismatchError, CheckpointError, checkpoint_kind, read_checkpoint
from model.mmtrans.checkpoint import load_mmtrans, mmtrans_hparams, read_mmtrans_config
from model.qcnet.checkpoint import check_base_variant, load_base
from model.qcnet.config import QCNetConfig
from model.variant import Variant


@dataclass(frozen=True)
class BaseCard:
    """A base checkpoint as the stages need it, read without building the model."""

    kind: str  # model.base.BASE_KINDS
    hparams: dict[str, Any]  # the architecture (a cache's ``base_hparams``)
    history_steps: int  # T
    future_steps: int  # F
    num_modes: int  # K
    feature_dim: int  # D of the mode features a cache stores per frame and mode
    config: Any  # QCNetConfig or MMTransConfig
    regions: torch.Tensor | None = field(default=None, compare=False)  # mmTrans's [M, 2]

    @classmethod
    def from_hparams(cls, hparams: Mapping[str, Any], source: str | os.PathLike) -> BaseCard:
        """The card of a checkpoint's ``hyper_parameters`` (``CheckpointError`` if unusable)."""
        hparams = dict(hparams)
        kind = checkpoint_kind({"state_dict": {}, "hyper_parameters": hparams}, source)
        if kind == MMTRANS:
            config, regions = read_mmtrans_config(hparams, source)
            return cls(MMTRANS, mmtrans_hparams(config, regions), config.history_steps,
                       config.future_steps, config.num_modes, config.proposal_dim, config,
                       regions)
        try:
            config = QCNetConfig.from_hparams(hparams)
        except (TypeError, ValueError) as err:
            raise CheckpointError(f"{source}: unusable hyper_parameters: {err}") from err
        return cls(QCNET, config.to_hparams(), config.num_historical_steps,
                   config.num_future_steps, config.num_modes, config.hidden_dim, config)

    def check_variant(self, variant: Variant, source: str | os.PathLike) -> None:
        """Raise ``BaseMismatchError`` unless the base runs ``variant``'s windows."""
        if self.kind == QCNET:
            check_base_variant(self.config, variant, source)
            return
        have = (self.history_steps, self.future_steps, self.num_modes)
        want = (variant.num_historical_steps, variant.num_future_steps, variant.num_modes)
        if have != want:
            raise BaseMismatchError(
                f"{source}: the {self.kind} base observes {have[0]} steps and predicts "
                f"{have[2]} modes of {have[1]}; variant {variant.name} needs {want[0]}, "
                f"{want[2]} modes of {want[1]}")


def base_card(path: str | os.PathLike, variant: Variant | None = None) -> BaseCard:
    """The base checkpoint at ``path``, checked against ``variant`` when given."""
    ckpt = read_checkpoint(path, trusted=False)
    checkpoint_kind(ckpt, path)
    card = BaseCard.from_hparams(ckpt["hyper_parameters"], path)
    if variant is not None:
        card.check_variant(variant, path)
    return card


def load_frozen(path: str | os.PathLike, variant: Variant | None = None
                ) -> tuple[torch.nn.Module, BaseCard]:
    """The base at ``path`` built and loaded strictly, in eval mode on CPU, with its info."""
    card = base_card(path, variant)
    if card.kind == MMTRANS:
        return load_mmtrans(path)[0], card
    return load_base(path), card

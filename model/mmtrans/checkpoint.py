"""mmTransformer base checkpoints: the same ``{"state_dict", "hyper_parameters"}`` layout as
QCNet's (``model.checkpoint``), marked ``"base": "mmtrans"``, with the training regions."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from model.base import MMTRANS
from model.checkpoint import (
    CheckpointError,
    checkpoint_kind,
    load_strict,
    read_checkpoint,
    write_checkpoint,
)
from model.mmtrans.config import MMTransConfig
from model.mmtrans.mmtransformer import MMTransformer


def mmtrans_hparams(config: MMTransConfig, regions: torch.Tensor) -> dict[str, Any]:
    """The ``hyper_parameters`` of an mmTransformer base: its kind, configuration and M
    region centroids [M, 2] (what its checkpoint and a cache's provenance record)."""
    return {"base": MMTRANS, **dataclasses.asdict(config), "regions": regions.tolist()}


def save_mmtrans(model: MMTransformer, regions: torch.Tensor, path: str | os.PathLike,
                 extra_hparams: Mapping[str, Any] | None = None) -> Path:
    """Write ``model`` and its M region centroids [M, 2] at ``path`` (atomically);
    ``extra_hparams`` (provenance) must not name a configuration field."""
    hparams = mmtrans_hparams(model.config, regions)
    clash = sorted(set(extra_hparams or {}) & set(hparams))
    if clash:
        raise ValueError(f"extra hyperparameters {clash} would override the model's own")
    return write_checkpoint(model, {**hparams, **(extra_hparams or {})}, path)


def read_mmtrans_config(hparams: Mapping[str, Any], path: str | os.PathLike
                        ) -> tuple[MMTransConfig, torch.Tensor]:
    """The configuration and regions an mmTransformer checkpoint's hyper_parameters give."""
    names = {f.name for f in dataclasses.fields(MMTransConfig)}
    try:
        config = MMTransConfig(**{k: v for k, v in hparams.items() if k in names})
        regions = torch.tensor(hparams["regions"], dtype=torch.float32)
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: unusable mmtrans hyper_parameters: {err}") from err
    if regions.dim() != 2 or regions.shape[1] != 2 or config.num_modes % regions.shape[0]:
        raise CheckpointError(f"{path}: regions {tuple(regions.shape)} do not fit "
                              f"{config.num_modes} proposals (need [M, 2], M dividing it)")
    return config, regions


def load_mmtrans(path: str | os.PathLike, trusted: bool = False
                 ) -> tuple[MMTransformer, torch.Tensor]:
    """An mmTransformer and its regions from ``path``, strictly, in eval mode on CPU."""
    ckpt = read_checkpoint(path, trusted)
    kind = checkpoint_kind(ckpt, path)
    if kind != MMTRANS:
        raise CheckpointError(f"{path}: its base is {kind}, not mmtrans")
    config, regions = read_mmtrans_config(ckpt["hyper_parameters"], path)
    model = MMTransformer(config)
    load_strict(model, ckpt["state_dict"], path)
    return model.eval(), regions

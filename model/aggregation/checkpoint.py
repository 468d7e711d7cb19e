"""Aggregation-decoder checkpoints, and the base decoder weights they start from.

A trained decoder is saved as ``{"state_dict", "hyper_parameters"}`` like the base, the
hyperparameters naming the aggregation, the base configuration and the provenance: the base
checkpoint's sha256 and the fingerprints of the caches it was trained and validated on. A
decoder only makes sense on the mode queries of the base it was trained with, so loading
with ``expect_base_sha`` refuses any other base.

A model- or dual-ensemble decoder (``input``: ``model``/``dual``, see
``pipeline.ensemble.cache``) also records the other members of its ensemble (``ensemble``:
each one's name, base sha256 and cache fingerprints); ``check_ensemble`` refuses it on another
set of bases. The primary base is the one of ``base_sha256``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from model.aggregation.decoder import AggregationDecoder
from model.aggregation.proposal import ProposalAggregation
from model.base import MMTRANS
from model.bases import BaseInfo, info_from_hparams
from model.checkpoint import (
    BaseMismatchError,
    CheckpointError,
    check_state_dict,
    checkpoint_kind,
    load_strict,
    read_checkpoint,
    write_checkpoint,
)
from model.mmtrans.proposal_head import ProposalHead
from model.qcnet.checkpoint import check_base_variant
from model.qcnet.config import QCNetConfig
from model.qcnet.modules.decoder import QCNetDecoder
from model.variant import Variant, get_variant

_PREFIX = "decoder."
#: Keys of a trained decoder's provenance (hyperparameters and ``agg.ckpt``).
PROVENANCE_KEYS = ("variant", "base_sha256", "cache_fingerprint", "val_cache_fingerprint")
#: What an aggregation decoder reads: the primary base's M frames (``temporal``), the R bases'
#: mean at the latest frame (``model``) or at every frame (``dual``); ``pipeline.ensemble.cache``
#: builds the last two.
INPUTS: tuple[str, ...] = ("temporal", "model", "dual", "latest")
#: The inputs that read other bases' caches (``--ensemble-base-ckpts``).
ENSEMBLE_INPUTS: tuple[str, ...] = ("model", "dual")
#: Ensemble provenance; decoders saved before model ensembling existed read as temporal ones.
ENSEMBLE_DEFAULTS: dict[str, Any] = {"input": "temporal", "ensemble": ()}


class ProvenanceError(CheckpointError):
    """A decoder trained on another base checkpoint or cache than the one it is used with."""


def read_base_decoder(path: str | os.PathLike) -> tuple[BaseInfo, dict[str, Tensor]]:
    """A base checkpoint's info and the weights its aggregation decoder starts from (QCNet:
    its decoder's; mmTrans: its proposal head's, as ``head.*``); its encoder is never built.

    Raises ``CheckpointError`` if those weights do not match the configuration.
    """
    ckpt = read_checkpoint(path, trusted=False)
    checkpoint_kind(ckpt, path)
    info = info_from_hparams(dict(ckpt["hyper_parameters"]), path)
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


def build_aggregation(hparams: Mapping[str, Any]) -> nn.Module:
    """The untrained decoder a checkpoint's ``hparams`` describe (agg, variant, agg_init and
    base_hparams), for the base kind those name."""
    variant = get_variant(hparams["variant"])
    horizon = variant.horizon_slice(variant.latest_step)
    info = info_from_hparams(dict(hparams["base_hparams"]), "base_hparams")
    if info.kind == MMTRANS:
        regions = torch.tensor(info.hparams["regions"], dtype=torch.float32)
        return ProposalAggregation(info.config, hparams["agg"], horizon, regions)
    return AggregationDecoder(info.config, hparams["agg"], horizon,
                              zero_init=hparams.get("agg_init", "zero") == "zero",
                              inject=hparams.get("inject", "refine"),
                              frame_dropout=hparams.get("frame_dropout", 0.0))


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
                     provenance: Mapping[str, Any]) -> Path:
    """Write a trained decoder with its provenance (``PROVENANCE_KEYS``), atomically."""
    missing = [k for k in PROVENANCE_KEYS if k not in provenance]
    if missing:
        raise ValueError(f"provenance lacks {missing}")
    hparams = {"agg": decoder.agg, "base_hparams": decoder.base_hparams,
               **{k: provenance[k] for k in PROVENANCE_KEYS},
               "input": provenance.get("input", ENSEMBLE_DEFAULTS["input"]),
               # The split whose minFDE chose the checkpoint (val for older checkpoints).
               "select_split": provenance.get("select_split", "val"),
               # Whom that minFDE scored: the split's focal agents, or every cached one.
               "select_agents": provenance.get("select_agents", "focal"),
               # cross_attn's init (decoders from before the choice were zero-initialised).
               "agg_init": provenance.get("agg_init", "zero"),
               # Where the frames enter and the training's frame dropout (study v3); older
               # decoders are the paper's refine-only ones, trained on every frame.
               "inject": getattr(decoder, "inject", "refine"),
               "frame_dropout": getattr(decoder, "frame_dropout", 0.0),
               "seed": provenance.get("seed"),  # the training's, for a seed table
               "ensemble": [dict(m) for m in provenance.get("ensemble", ())]}
    return write_checkpoint(decoder, hparams, path)


def check_provenance(hparams: Mapping[str, Any], source: str, expect_base_sha: str | None,
                     expect_cache_fingerprint: str | None = None,
                     expect_input: str | None = None) -> None:
    """Raise ``ProvenanceError`` naming the field if ``hparams`` come from other inputs."""
    what = {"base_sha256": "the mode queries of another base checkpoint",
            "cache_fingerprint": "the mode queries of another cache",
            "input": "another input (temporal, model or dual ensemble)"}
    for key, wanted in (("base_sha256", expect_base_sha),
                        ("cache_fingerprint", expect_cache_fingerprint),
                        ("input", expect_input)):
        have = hparams.get(key, ENSEMBLE_DEFAULTS.get(key))
        if wanted is not None and have != wanted:
            raise ProvenanceError(f"{source}: {key} is {have!r}, expected {wanted!r}: the "
                                  f"decoder was trained on {what[key]}")


def check_aggregation(hparams: Mapping[str, Any], source: str | os.PathLike,
                      base: QCNetConfig | BaseInfo, variant: Variant) -> None:
    """Raise ``BaseMismatchError`` unless the decoder of ``hparams`` fits the base of
    ``base`` and ``variant``: trained for that variant, on a base of the same architecture,
    whose steps and modes are the variant's (``check_base_variant``)."""
    if hparams["variant"] != variant.name:
        raise BaseMismatchError(f"{source}: decoder trained for variant {hparams['variant']}; "
                                f"the command runs variant {variant.name}")
    info = info_from_hparams(dict(hparams["base_hparams"]), source)
    if isinstance(base, BaseInfo) and (info.kind != base.kind or info.kind == MMTRANS):
        info.check_variant(variant, f"{source} (its base)")
        if info.hparams != base.hparams:
            raise BaseMismatchError(f"{source}: decoder trained on another {info.kind} base "
                                    f"than this {base.kind} one")
        return
    base = base.config if isinstance(base, BaseInfo) else base
    trained = info.config
    check_base_variant(trained, variant, source, what="decoder's base")
    diffs = trained.differences(base)
    if diffs:
        detail = ", ".join(f"{n}={getattr(trained, n)!r} (base has {getattr(base, n)!r})"
                           for n in diffs[:5])
        raise BaseMismatchError(f"{source}: decoder trained on another base architecture: "
                                f"{detail}")


def check_ensemble(hparams: Mapping[str, Any], source: str,
                   expect_members: Sequence[Mapping[str, str]]) -> None:
    """Raise ``ProvenanceError`` unless the decoder's other ensemble members are
    ``expect_members`` (in any order), compared on the keys the expected members give:
    ``base_sha256``, and e.g. ``cache_fingerprint`` to also pin their caches."""
    keys = sorted({k for m in expect_members for k in m} or {"base_sha256"})
    recorded = hparams.get("ensemble", ENSEMBLE_DEFAULTS["ensemble"])
    have = sorted(tuple(m.get(k) for k in keys) for m in recorded)
    want = sorted(tuple(m.get(k) for k in keys) for m in expect_members)
    if have != want:
        raise ProvenanceError(f"{source}: trained with the ensemble members {have} "
                              f"({', '.join(keys)}), expected {want}: the decoder was trained "
                              "on the mode queries of another set of bases")


def load_aggregation(path: str | os.PathLike, expect_base_sha: str | None = None,
                     expect_cache_fingerprint: str | None = None
                     ) -> tuple[AggregationDecoder, dict[str, Any]]:
    """Load a trained decoder (eval mode, CPU) and its hyperparameters, strictly.

    Raises ``ProvenanceError`` if it was trained with another base checkpoint or cache than
    expected, ``CheckpointError`` if the file does not hold such a decoder.
    """
    ckpt = read_checkpoint(path, trusted=False)
    if not isinstance(ckpt, Mapping) or not {"state_dict", "hyper_parameters"} <= set(ckpt):
        raise CheckpointError(f"{path}: expected a dict with state_dict and hyper_parameters")
    hparams = {**ENSEMBLE_DEFAULTS, **ckpt["hyper_parameters"]}
    missing = [k for k in ("agg", "base_hparams", *PROVENANCE_KEYS) if k not in hparams]
    if missing:
        raise CheckpointError(f"{path}: not an aggregation decoder (no {', '.join(missing)})")
    if hparams["input"] not in INPUTS:
        raise CheckpointError(f"{path}: unknown input {hparams['input']!r}")
    check_provenance(hparams, str(path), expect_base_sha, expect_cache_fingerprint)
    decoder = build_aggregation(hparams)
    load_strict(decoder, ckpt["state_dict"], path)
    return decoder.eval(), hparams

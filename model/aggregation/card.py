"""What a trained aggregation decoder is, as one frozen record read once from its checkpoint.

A decoder's card names what it reads (``input``: the base's M frames, the latest alone, or an
ensemble of bases), how it aggregates (``agg``, ``agg_init``, ``inject``, ``frame_dropout``),
the base it runs on (``base_hparams``, ``base_sha256``), the caches it was trained and selected
on, and whom the selection scored. Every check a stage makes of a decoder against its inputs is
a method here, so a stage holds a ``DecoderCard``, never the checkpoint's dict.

Checkpoints written before the card existed have no ``card_version``; ``from_hparams`` reads
them with the defaults their era had (the paper's refine-only, zero-initialised, temporal
decoder, chosen on val's focal agents).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from functools import cached_property
from typing import Any

from model.base import MMTRANS
from model.bases import BaseCard
from model.checkpoint import BaseMismatchError, CheckpointError
from model.qcnet.checkpoint import check_base_variant
from model.qcnet.config import QCNetConfig
from model.variant import Variant, get_variant

#: The card's layout; 1 is every checkpoint written before it was recorded.
CARD_VERSION = 2
#: What an aggregation decoder reads: the primary base's M frames (``temporal``), the R bases'
#: mean at the latest frame (``model``) or at every frame (``dual``), or the latest frame alone
#: (``latest``, the study's control); ``pipeline.ensemble.cache`` builds the ensemble ones.
INPUTS: tuple[str, ...] = ("temporal", "model", "dual", "latest")
#: The inputs that read other bases' caches (``--ensemble-base-ckpts``).
ENSEMBLE_INPUTS: tuple[str, ...] = ("model", "dual")
#: Fields every card has, in every version.
REQUIRED = ("agg", "base_hparams", "variant", "base_sha256", "cache_fingerprint",
            "val_cache_fingerprint")


class ProvenanceError(CheckpointError):
    """A decoder trained on another base checkpoint or cache than the one it is used with."""


@dataclass(frozen=True)
class DecoderCard:
    """One trained aggregation decoder's record (``hyper_parameters`` of its ``agg.ckpt``)."""

    agg: str  # add, mean, cross_attn (QCNet) or add, mean (mmTrans)
    variant: str  # model.variant name
    base_hparams: Mapping[str, Any]  # the base's architecture (``BaseCard.hparams``)
    base_sha256: str
    cache_fingerprint: str  # the train cache's
    val_cache_fingerprint: str  # the selection split's cache's
    input: str = "temporal"  # INPUTS
    agg_init: str = "zero"  # cross_attn's init: zero (older decoders) or standard
    inject: str = "refine"  # where the frames enter: refine (the paper) or propose
    frame_dropout: float = 0.0  # training-only probability of hiding an earlier frame
    select_split: str = "val"  # the split whose minFDE chose the epoch
    select_agents: str = "focal"  # whom that minFDE scored: focal, or every cached agent
    select_shard_fingerprint: str | None = None  # the selection split's shards
    seed: int | None = None  # the training's
    #: The other ensemble members: name, base_sha256, cache_fingerprint, val_cache_fingerprint.
    ensemble: tuple[Mapping[str, str], ...] = ()
    card_version: int = field(default=CARD_VERSION)

    @classmethod
    def from_hparams(cls, hparams: Mapping[str, Any], source: str | os.PathLike
                     ) -> DecoderCard:
        """The card of a checkpoint's ``hyper_parameters``, any version (``CheckpointError``
        naming ``source`` if they are not an aggregation decoder's)."""
        missing = [k for k in REQUIRED if k not in hparams]
        if missing:
            raise CheckpointError(f"{source}: not an aggregation decoder (no "
                                  f"{', '.join(missing)})")
        version = int(hparams.get("card_version", 1))
        if version > CARD_VERSION:
            raise CheckpointError(f"{source}: card version {version} is newer than this "
                                  f"code's {CARD_VERSION}")
        known = {f.name for f in fields(cls)}
        values = {k: v for k, v in hparams.items() if k in known and v is not None}
        values["ensemble"] = tuple(dict(m) for m in values.get("ensemble", ()))
        values["base_hparams"] = dict(values["base_hparams"])
        card = cls(**{**values, "card_version": CARD_VERSION})
        if card.input not in INPUTS:
            raise CheckpointError(f"{source}: unknown input {card.input!r}")
        return card

    def to_hparams(self) -> dict[str, Any]:
        """The card as a checkpoint's ``hyper_parameters`` (plain containers only)."""
        out = asdict(self)
        out["base_hparams"] = dict(self.base_hparams)
        out["ensemble"] = [dict(m) for m in self.ensemble]
        return out

    @cached_property
    def base(self) -> BaseCard:
        """The card of the base the decoder was trained on."""
        return BaseCard.from_hparams(dict(self.base_hparams), "base_hparams")

    def check_variant(self, variant: Variant, source: str | os.PathLike) -> None:
        """Raise ``BaseMismatchError`` unless the decoder was trained for ``variant``."""
        if self.variant != variant.name:
            raise BaseMismatchError(f"{source}: decoder trained for variant {self.variant}; "
                                    f"the command runs variant {variant.name}")

    def check_provenance(self, source: str | os.PathLike, base_sha256: str | None = None,
                         cache_fingerprint: str | None = None, input: str | None = None
                         ) -> None:
        """Raise ``ProvenanceError`` naming the field if the decoder came from other inputs
        (a None expectation is not checked)."""
        what = {"base_sha256": "the mode queries of another base checkpoint",
                "cache_fingerprint": "the mode queries of another cache",
                "input": "another input (temporal, model or dual ensemble)"}
        for key, wanted in (("base_sha256", base_sha256),
                            ("cache_fingerprint", cache_fingerprint), ("input", input)):
            have = getattr(self, key)
            if wanted is not None and have != wanted:
                raise ProvenanceError(f"{source}: {key} is {have!r}, expected {wanted!r}: the "
                                      f"decoder was trained on {what[key]}")

    def check_fits(self, base: QCNetConfig | BaseCard, variant: Variant,
                   source: str | os.PathLike) -> None:
        """Raise ``BaseMismatchError`` unless the decoder fits the base ``base`` and
        ``variant``: trained for that variant, on a base of the same architecture, whose
        steps and modes are the variant's."""
        self.check_variant(variant, source)
        trained = self.base
        if isinstance(base, BaseCard) and (trained.kind != base.kind or trained.kind == MMTRANS):
            trained.check_variant(variant, f"{source} (its base)")
            if trained.hparams != base.hparams:
                raise BaseMismatchError(f"{source}: decoder trained on another {trained.kind} "
                                        f"base than this {base.kind} one")
            return
        config = base.config if isinstance(base, BaseCard) else base
        check_base_variant(trained.config, variant, source, what="decoder's base")
        diffs = trained.config.differences(config)
        if diffs:
            detail = ", ".join(f"{n}={getattr(trained.config, n)!r} (base has "
                               f"{getattr(config, n)!r})" for n in diffs[:5])
            raise BaseMismatchError(f"{source}: decoder trained on another base architecture: "
                                    f"{detail}")

    def check_ensemble(self, members: Sequence[Mapping[str, str]],
                       source: str | os.PathLike) -> None:
        """Raise ``ProvenanceError`` unless the decoder's other ensemble members are
        ``members`` (in any order), compared on the keys they give: ``base_sha256``, and
        e.g. ``cache_fingerprint`` to also pin their caches."""
        keys = sorted({k for m in members for k in m} or {"base_sha256"})
        have = sorted(tuple(m.get(k) for k in keys) for m in self.ensemble)
        want = sorted(tuple(m.get(k) for k in keys) for m in members)
        if have != want:
            raise ProvenanceError(f"{source}: trained with the ensemble members {have} "
                                  f"({', '.join(keys)}), expected {want}: the decoder was "
                                  "trained on the mode queries of another set of bases")

    def check_resumes(self, previous: DecoderCard, source: str | os.PathLike) -> None:
        """Raise unless ``previous`` (a run's last state) was trained on this card's inputs:
        Lightning would restore its weights silently."""
        previous.check_provenance(source, self.base_sha256, self.cache_fingerprint, self.input)
        previous.check_ensemble(self.ensemble, source)
        previous.check_fits(self.base, get_variant(self.variant), source)

"""QCNet hyperparameters under the reference's ``hyper_parameters`` names."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from model.variant import Variant

# Embedding-table sizes fixed by the preprocessing vocabularies (spec section 1); a
# checkpoint only works with these index orders.
NUM_AGENT_TYPES = 10
NUM_POINT_TYPES = 17
NUM_POINT_SIDES = 3
NUM_POLYGON_TYPES = 4
NUM_POLYGON_INTERSECTIONS = 3
NUM_PL2PL_TYPES = 5


@dataclass(frozen=True)
class QCNetConfig:
    """The reference QCNet hyperparameters; defaults are the AV2 configuration.

    ``extra`` keeps hyperparameters this code does not know (from someone else's checkpoint)
    so that saving writes them back; it is not part of equality.
    """

    dataset: str = "argoverse_v2"
    input_dim: int = 2
    hidden_dim: int = 128
    output_dim: int = 2
    output_head: bool = False
    num_historical_steps: int = 50
    num_future_steps: int = 60
    num_modes: int = 6
    num_recurrent_steps: int = 3
    num_freq_bands: int = 64
    num_map_layers: int = 1
    num_agent_layers: int = 2
    num_dec_layers: int = 2
    num_heads: int = 8
    head_dim: int = 16
    dropout: float = 0.1
    pl2pl_radius: float = 150
    time_span: int | None = 10
    pl2a_radius: float = 50
    a2a_radius: float = 50
    num_t2m_steps: int | None = 30
    pl2m_radius: float = 150
    a2m_radius: float = 150
    # Optimiser settings: saved with the model, but not part of its architecture.
    lr: float = field(default=5e-4, metadata={"optim": True})
    weight_decay: float = field(default=1e-4, metadata={"optim": True})
    T_max: int = field(default=64, metadata={"optim": True})
    extra: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.input_dim != 2 or self.output_dim != 2:
            raise ValueError("only input_dim = output_dim = 2 is implemented")
        if self.output_head:
            raise ValueError("output_head=True (heading heads) is not implemented")
        if self.num_future_steps % self.num_recurrent_steps:
            # 2F/R must be whole and even, or one recurrent step's x and y would belong to
            # different future steps (spec section 8).
            raise ValueError(
                f"num_recurrent_steps={self.num_recurrent_steps} must divide "
                f"num_future_steps={self.num_future_steps}"
            )
        if self.num_t2m_steps is not None and self.num_t2m_steps > self.num_historical_steps:
            raise ValueError("num_t2m_steps cannot exceed num_historical_steps")

    @property
    def span(self) -> int:
        """Temporal-edge span tau (``time_span``, None means T)."""
        return self.num_historical_steps if self.time_span is None else self.time_span

    @property
    def t2m_steps(self) -> int:
        """History steps the decoder attends to (``num_t2m_steps``, None means T)."""
        return self.num_historical_steps if self.num_t2m_steps is None else self.num_t2m_steps

    @property
    def first_encoded_step(self) -> int:
        """First history step any output depends on: the agent encoder skips earlier ones.

        The decoder reads the last ``t2m_steps`` agent-steps and each of the
        ``num_agent_layers`` temporal attentions looks back ``span`` steps, so no output
        depends on a step before ``T - t2m_steps - num_agent_layers * span``. The reference
        configurations reach back to step 0; ``small`` skips 70 % of its history.
        """
        reach = self.t2m_steps + self.num_agent_layers * self.span
        return max(0, self.num_historical_steps - reach)

    def to_hparams(self) -> dict[str, Any]:
        """The Lightning ``hyper_parameters`` dict (reference names first, then extras)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "extra"}
        return {**out, **self.extra}

    @classmethod
    def from_hparams(cls, hparams: Mapping[str, Any]) -> QCNetConfig:
        """Build from a checkpoint's ``hyper_parameters``; unknown keys go to ``extra``."""
        names = {f.name for f in dataclasses.fields(cls)} - {"extra"}
        known = {k: v for k, v in hparams.items() if k in names}
        extra = {k: v for k, v in hparams.items() if k not in names}
        return cls(**known, extra=extra)

    def differences(self, other: QCNetConfig, include_optim: bool = False) -> list[str]:
        """Names of the fields whose values differ, in field order.

        The optimiser fields (lr, weight_decay, T_max) count only with ``include_optim``.
        """
        return [
            f.name
            for f in dataclasses.fields(self)
            if f.compare
            and (include_optim or not f.metadata.get("optim", False))
            and getattr(self, f.name) != getattr(other, f.name)
        ]

    def with_overrides(self, items: Sequence[str]) -> QCNetConfig:
        """A copy with ``NAME=VALUE`` settings applied (``None`` for an optional field).

        Only architecture fields the variant does not fix can be set: the steps and modes come
        from the variant, the optimiser fields from their own options.
        """
        fixed = {"num_historical_steps", "num_future_steps", "num_modes", "extra"}
        settable = {f.name: f for f in dataclasses.fields(self)
                    if f.name not in fixed and not f.metadata.get("optim", False)}
        changes: dict[str, Any] = {}
        for item in items:
            name, sep, text = item.partition("=")
            if not sep or name not in settable:
                raise ValueError(f"cannot set {item!r}: expected NAME=VALUE with NAME one of "
                                 f"{', '.join(sorted(settable))}")
            kind = str(settable[name].type)
            try:
                if text == "None" and "None" in kind:
                    changes[name] = None
                elif kind.startswith("bool"):
                    changes[name] = {"true": True, "false": False}[text.lower()]
                elif kind.startswith("int"):
                    changes[name] = int(text)
                elif kind.startswith("float"):
                    changes[name] = float(text)
                else:
                    changes[name] = text
            except (KeyError, ValueError):
                raise ValueError(f"cannot set {item!r}: {name} must be {kind}") from None
        return dataclasses.replace(self, **changes)

    @classmethod
    def for_variant(cls, variant: Variant, size: Literal["full", "small"] = "full") -> QCNetConfig:
        """The reference AV2 model (``full``) or a CPU-trainable one (``small``) for a variant.

        Both take T, F, R and K from the variant; ``small`` only shrinks widths, depths and
        radii, so it shares the code and the checkpoint layout.
        """
        timing = {
            "num_historical_steps": variant.num_historical_steps,
            "num_future_steps": variant.num_future_steps,
            "num_recurrent_steps": variant.num_recurrent_steps,
            "num_modes": variant.num_modes,
        }
        t2m = min(30, variant.num_historical_steps)
        if size == "full":
            return cls(**timing, num_t2m_steps=t2m)
        if size == "small":
            # Widths, depths and especially the edge counts (radii, spans) shrink: the
            # per-edge Fourier embeddings and attention dominate the cost. The map radii and
            # frequencies are kept large enough for the base to follow lanes through a
            # junction (reports/README.md's demo section compares smaller ones).
            return cls(
                **timing,
                hidden_dim=64,
                num_freq_bands=16,
                num_map_layers=1,
                num_agent_layers=1,
                num_dec_layers=1,
                num_heads=4,
                head_dim=16,
                pl2pl_radius=50,
                pl2a_radius=30,
                a2a_radius=20,
                pl2m_radius=80,
                a2m_radius=50,
                time_span=5,
                num_t2m_steps=min(10, variant.num_historical_steps),
            )
        raise ValueError(f"unknown model size {size!r}; choose 'full' or 'small'")

"""QCNet base checkpoints: the reference's parameter names and hyperparameters, so the
released QCNet checkpoints and ours are interchangeable."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from model.base import QCNET
from model.checkpoint import (
    BaseMismatchError,
    CheckpointError,
    checkpoint_kind,
    first_names,
    load_strict,
    read_checkpoint,
    write_checkpoint,
)
from model.qcnet.config import QCNetConfig
from model.qcnet.network import QCNet
from model.variant import Variant


def _check_qcnet(ckpt: Any, path: str | os.PathLike) -> None:
    """Raise ``CheckpointError`` unless ``ckpt`` is laid out as a checkpoint of a QCNet."""
    kind = checkpoint_kind(ckpt, path)
    if kind != QCNET:
        raise CheckpointError(f"{path}: its base is {kind}; this command runs QCNet bases")


def read_base_config(path: str | os.PathLike) -> QCNetConfig:
    """A base checkpoint's configuration, without building the model."""
    ckpt = read_checkpoint(path, trusted=False)
    _check_qcnet(ckpt, path)
    try:
        return QCNetConfig.from_hparams(ckpt["hyper_parameters"])
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: unusable hyper_parameters: {err}") from err


def check_base_variant(config: QCNetConfig, variant: Variant, source: str | os.PathLike,
                       what: str = "base") -> None:
    """Raise ``BaseMismatchError`` unless a base of ``config`` can run ``variant``'s windows.

    The variant fixes the observed steps T, the predicted steps F and the mode count K; the
    base's recurrent steps must divide F. Commands call this before any forward, since a
    mismatch otherwise surfaces only when a window's outputs are stored, after the base ran.
    """
    problems = []
    have = (config.num_historical_steps, config.num_future_steps)
    want = (variant.num_historical_steps, variant.num_future_steps)
    if have != want:
        problems.append(f"{what} predicts {have[1]} steps from {have[0]}; variant "
                        f"{variant.name} needs {want[1]} from {want[0]}")
    if want[1] % config.num_recurrent_steps:
        problems.append(f"{what}'s {config.num_recurrent_steps} recurrent steps do not divide "
                        f"variant {variant.name}'s {want[1]} predicted steps")
    if config.num_modes != variant.num_modes:
        problems.append(f"{what} predicts {config.num_modes} modes; variant {variant.name} "
                        f"needs {variant.num_modes}")
    if problems:
        raise BaseMismatchError(f"{source}: " + "; ".join(problems))


def load_base(
    path: str | os.PathLike,
    expected: QCNetConfig | None = None,
    trusted: bool = False,
    variant: Variant | None = None,
) -> QCNet:
    """Load a QCNet from a Lightning-style checkpoint, strictly, in eval mode on CPU.

    Raises ``CheckpointError`` if the layout is wrong, if the hyperparameters differ from
    ``expected`` (architecture fields; the optimiser fields are ignored), or if any key or
    shape of the state_dict does not match the model those hyperparameters build;
    ``BaseMismatchError`` if they do not fit ``variant`` (see ``check_base_variant``).
    """
    ckpt = read_checkpoint(path, trusted)
    _check_qcnet(ckpt, path)
    try:
        config = QCNetConfig.from_hparams(ckpt["hyper_parameters"])
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: unusable hyper_parameters: {err}") from err
    if variant is not None:
        check_base_variant(config, variant, path)
    if expected is not None:
        diffs = expected.differences(config)
        if diffs:
            detail = [
                f"{n}={getattr(config, n)!r} (expected {getattr(expected, n)!r})" for n in diffs
            ]
            raise CheckpointError(f"{path}: hyperparameters differ: {first_names(detail)}")
    model = QCNet(config)
    load_strict(model, ckpt["state_dict"], path)
    return model.eval()


def save_base(
    model: QCNet, path: str | os.PathLike, extra_hparams: Mapping[str, Any] | None = None
) -> Path:
    """Write ``model`` in the reference layout (atomically); returns the path.

    ``extra_hparams`` are stored next to the configuration (e.g. provenance); they must not
    contradict a configuration field.
    """
    hparams = model.config.to_hparams()
    for key, value in (extra_hparams or {}).items():
        if key in hparams and hparams[key] != value:
            raise ValueError(f"extra hyperparameter {key}={value!r} contradicts the config")
        hparams[key] = value
    return write_checkpoint(model, hparams, path)

"""Checkpoints of any kind, in the reference's Lightning layout: reading, writing, strict loading.

A checkpoint is ``{"state_dict": {...}, "hyper_parameters": {...}}``; each kind's own
format (QCNet's in ``model.qcnet.checkpoint``, mmTrans's in ``model.mmtrans.checkpoint``,
the decoders' in ``model.aggregation.checkpoint``) is built on these.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from model.base import kind_of
from model.errors import InputError

# How many offending names an error message lists.
_SHOWN = 5


class CheckpointError(InputError):
    """A checkpoint does not match the model or configuration it is loaded for."""


class BaseMismatchError(CheckpointError):
    """A base whose steps or modes are not the variant's: every window would fail late."""


def first_names(names: list[str]) -> str:
    more = f" (+{len(names) - _SHOWN} more)" if len(names) > _SHOWN else ""
    return ", ".join(names[:_SHOWN]) + more


def read_checkpoint(path: str | os.PathLike, trusted: bool) -> Mapping[str, Any]:
    """Load a checkpoint dict; unpickling arbitrary objects only when ``trusted``.

    Raises ``CheckpointError`` for a file torch cannot read (truncated, not a checkpoint).
    """
    try:
        return _torch_load(path, trusted)
    except (RuntimeError, EOFError) as err:
        # torch's messages run over several lines (the zip reader's C++ frames): keep one.
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(f"{path}: not a readable checkpoint (truncated or not a torch "
                              f"file?): {first}") from err


def _torch_load(path: str | os.PathLike, trusted: bool) -> Mapping[str, Any]:
    if trusted:
        return torch.load(path, map_location="cpu", weights_only=False)
    safe: list[Any] = []
    try:  # Lightning stores hyper_parameters as an AttributeDict, a plain dict subclass.
        from lightning.fabric.utilities.data import AttributeDict

        safe.append(AttributeDict)
    except ImportError:
        pass
    try:
        with torch.serialization.safe_globals(safe):
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        if not zipfile.is_zipfile(path):  # torch writes zip archives since 1.6
            raise CheckpointError(f"{path}: not a checkpoint (not a torch file)") from err
        # torch's message is a paragraph about weights_only; its reason is one line of it.
        lines = [line for line in str(err).splitlines() if "Unsupported global" in line]
        reason = lines[0].strip() if lines else type(err).__name__
        raise CheckpointError(
            f"{path}: holds objects beyond tensors and plain containers ({reason}); "
            "pass trusted=True to unpickle it if you trust its source"
        ) from err


def checkpoint_kind(ckpt: Any, path: str | os.PathLike) -> str:
    """The base kind of ``ckpt`` (``model.base.kind_of``); ``CheckpointError`` unless it is
    laid out as ``{"state_dict", "hyper_parameters"}`` and names a known kind."""
    if not isinstance(ckpt, Mapping) or not {"state_dict", "hyper_parameters"} <= set(ckpt):
        raise CheckpointError(f"{path}: expected a dict with state_dict and hyper_parameters")
    try:
        return kind_of(ckpt["hyper_parameters"])
    except InputError as err:
        raise CheckpointError(f"{path}: {err}") from None


def check_state_dict(model: torch.nn.Module, state_dict: Mapping[str, torch.Tensor]) -> None:
    """Raise ``CheckpointError`` unless ``state_dict`` has exactly the model's keys and shapes."""
    own = model.state_dict()
    missing = [k for k in own if k not in state_dict]
    unexpected = [k for k in state_dict if k not in own]
    problems = []
    if missing:
        problems.append(f"missing keys: {first_names(missing)}")
    if unexpected:
        problems.append(f"unexpected keys: {first_names(unexpected)}")
    wrong = [
        f"{k} {tuple(state_dict[k].shape)} != {tuple(v.shape)}"
        for k, v in own.items()
        if k in state_dict and tuple(state_dict[k].shape) != tuple(v.shape)
    ]
    if wrong:
        problems.append(f"shape mismatches (checkpoint != model): {first_names(wrong)}")
    if problems:
        raise CheckpointError("; ".join(problems))
    # Tied modules appear under several names; their entries must agree.
    seen: dict[int, str] = {}
    for key, tensor in own.items():
        first = seen.setdefault(tensor.data_ptr(), key)
        if first != key and not torch.equal(state_dict[first], state_dict[key]):
            raise CheckpointError(f"aliased entries {first} and {key} differ")


def load_strict(model: torch.nn.Module, state_dict: Mapping[str, torch.Tensor],
                path: str | os.PathLike) -> None:
    """``model.load_state_dict(state_dict, strict=True)`` after ``check_state_dict``, whose
    error names ``path``."""
    try:
        check_state_dict(model, state_dict)
    except CheckpointError as err:
        raise CheckpointError(f"{path}: {err}") from None
    model.load_state_dict(state_dict, strict=True)


def write_checkpoint(module: torch.nn.Module, hparams: Mapping[str, Any],
                     path: str | os.PathLike) -> Path:
    """``{"state_dict", "hyper_parameters"}`` of ``module`` at ``path``, written atomically."""
    state_dict = {k: v.detach().cpu() for k, v in module.state_dict().items()}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"state_dict": state_dict, "hyper_parameters": dict(hparams)}, tmp)
    os.replace(tmp, path)
    return path


def sha256_file(path: str | os.PathLike, chunk_bytes: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes (checkpoint provenance)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk_bytes):
            digest.update(block)
    return digest.hexdigest()

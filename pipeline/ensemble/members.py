"""Ensemble members: a base checkpoint's name and query-cache root; per-model options.

The cache layout (``<root>/<variant>/<split>.zarr``) does not key on the base, so each member
gets its own root ``<ensemble root>/<member name>``, derived from the checkpoint alone so
that ``cache-ensemble``, ``train-agg`` and ``eval-val`` find the same caches.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from pathlib import Path

from model.checkpoint import sha256_file
from model.errors import InputError

#: Hex digits of the checkpoint's sha256 in a member name.
SHA_DIGITS = 8


def add_ensemble_arguments(parser: argparse.ArgumentParser) -> None:
    """The options naming a model ensemble's other bases and their caches (train-agg,
    eval-val)."""
    parser.add_argument("--ensemble-base-ckpts", type=Path, nargs="*", default=[],
                        help="the ensemble's other bases (--base-ckpt is the primary)")
    parser.add_argument("--ensemble-cache", type=Path, default=None,
                        help="root of their caches, as cache-ensemble --out (default "
                             "<cache>/ens)")


def member_name(base_ckpt: str | os.PathLike) -> str:
    """``<run folder>-<sha256 prefix>`` for ``.../<run>/base.ckpt``, else ``<stem>-<prefix>``.

    The folder keeps names readable (``base-50_60-small-s2024-1a2b3c4d``); the sha prefix ties
    the cache to the checkpoint's bytes, so a retrained base gets a fresh cache root instead
    of one built from its predecessor.
    """
    path = Path(base_ckpt)
    stem = path.parent.name if path.name == "base.ckpt" and path.parent.name else path.stem
    return f"{stem}-{sha256_file(path)[:SHA_DIGITS]}"


def member_cache_root(root: str | os.PathLike, base_ckpt: str | os.PathLike) -> Path:
    """The query-cache root of one member under the ensemble root."""
    return Path(root) / member_name(base_ckpt)


def forwarded(rest: Sequence[str], owned: Sequence[str], command: str) -> list[str]:
    """The options after ``--`` that go to every member's ``command``, minus the ``--``.

    Refuses options in ``owned``: those the ensemble command sets per member.
    """
    args = list(rest[1:] if rest and rest[0] == "--" else rest)
    for arg in args:
        if arg.split("=", 1)[0] in owned:
            raise InputError(f"{arg.split('=', 1)[0]} is set per member; do not pass it to "
                             f"{command} (owned: {', '.join(owned)})")
    return args

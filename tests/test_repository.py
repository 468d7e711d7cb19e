"""The repository stays light: tracked weights are weights only, and no file is over 8 MB
(a weights-only checkpoint 12 MB), except the resume states of the runs
``data/weights/README.md`` lists as in flight."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
MAX_BYTES = 8 * 1024 * 1024
#: What a shipped checkpoint may hold: its weights and its record.
WEIGHTS_ONLY = {"state_dict", "hyper_parameters"}
#: A weights-only checkpoint may be larger than other files: the public-size mmTransformer
#: base (2,208,989 float32 parameters) is 8.8 MB by itself, and splitting or rounding its
#: weights to fit would not make the repository lighter.
MAX_WEIGHTS_BYTES = 12 * 1024 * 1024


def tracked() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True,
                             check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return [ROOT / name for name in out.decode().split("\0") if name]


def in_flight() -> list[Path]:
    """The folders of the README's "Runs in flight" list."""
    text = (ROOT / "data" / "weights" / "README.md").read_text()
    section = text.split("## Runs in flight", 1)[1].split("\n## ", 1)[0]
    return [ROOT / "data" / "weights" / m.strip("/")
            for m in re.findall(r"^- `([^`]+)`", section, flags=re.M)]


def excused(path: Path) -> bool:
    return path.name == "last.ckpt" and any(f in path.parents for f in in_flight())


def extra_keys(path: Path) -> set[str]:
    """What a checkpoint holds besides its weights and record (an optimiser's state, say)."""
    return set(torch.load(path, map_location="cpu", weights_only=False, mmap=True)) - WEIGHTS_ONLY


def size_limit(path: Path) -> int:
    weights = path.suffix == ".ckpt" and not extra_keys(path)
    return MAX_WEIGHTS_BYTES if weights else MAX_BYTES


def test_the_in_flight_list_names_existing_folders():
    assert all(folder.is_dir() for folder in in_flight())


def test_no_tracked_file_is_over_its_size_limit():
    big = [(str(p.relative_to(ROOT)), p.stat().st_size) for p in tracked()
           if p.is_file() and p.stat().st_size > MAX_BYTES and not excused(p)
           and p.stat().st_size > size_limit(p)]
    assert big == []


def test_tracked_checkpoints_are_weights_only():
    heavy = []
    for path in (p for p in tracked() if p.suffix == ".ckpt" and p.is_file()):
        if excused(path):
            continue
        if extra := extra_keys(path):
            heavy.append((str(path.relative_to(ROOT)), sorted(extra)))
    assert heavy == []


def test_every_shipped_decoder_reads_through_its_card():
    """Decoders shipped before the card had a version load through its one converter."""
    from model.aggregation.card import CARD_VERSION
    from model.aggregation.checkpoint import load_aggregation

    decoders = [p for p in tracked() if p.name == "agg.ckpt" and p.is_file()]
    assert decoders, "no shipped decoder"
    for path in decoders:
        _, card = load_aggregation(path)
        assert card.card_version == CARD_VERSION and card.base.kind in ("qcnet", "mmtrans")


def test_only_a_weights_only_checkpoint_gets_the_larger_limit(tmp_path):
    weights = {"state_dict": {"w": torch.zeros(4)}, "hyper_parameters": {}}
    torch.save(weights, tmp_path / "base.ckpt")
    torch.save({**weights, "optimizer_states": []}, tmp_path / "last.ckpt")
    (tmp_path / "world.parquet").write_bytes(b"x")
    assert size_limit(tmp_path / "base.ckpt") == MAX_WEIGHTS_BYTES
    assert size_limit(tmp_path / "last.ckpt") == MAX_BYTES
    assert size_limit(tmp_path / "world.parquet") == MAX_BYTES

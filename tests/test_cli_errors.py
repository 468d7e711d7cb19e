"""``tempens``'s error format through the console script: one line, status 2 for input errors,
and the traceback only with ``--debug`` / ``TEMPENS_DEBUG=1``."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import zarr
from av2_testing import tiny_base_config

from model.checkpoint import sha256_file
from model.errors import InputError, StageError
from model.qcnet.checkpoint import save_base
from model.qcnet.network import QCNet
from model.variant import V50_60
from pipeline.cache.store import KIND, provenance
from pipeline.cli import exit_code

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    return save_base(QCNet(tiny_base_config(V50_60)),
                     tmp_path_factory.mktemp("cli") / "base.ckpt")


def tempens(*argv: str, debug: bool = False) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "TEMPENS_DEBUG"}
    if debug:
        env["TEMPENS_DEBUG"] = "1"
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *argv], capture_output=True,
                          text=True, cwd=REPO, env=env, timeout=300)


def one_line_error(proc: subprocess.CompletedProcess, command: str, status: int = 2) -> str:
    assert proc.returncode == status, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    prefix = f"tempens {command}: error: "
    assert lines[0].startswith(prefix)
    return lines[0].removeprefix(prefix)


def cache_queries(ckpt: Path, tmp: Path, variant: str = "50_60") -> list[str]:
    return ["cache-queries", "--variant", variant, "--split", "val", "--base-ckpt", str(ckpt),
            "--shards", str(tmp / "shards"), "--out", str(tmp / "cache")]


def train_agg(ckpt: Path, cache: Path, tmp: Path) -> list[str]:
    return ["train-agg", "--variant", "50_60", "--base-ckpt", str(ckpt), "--cache", str(cache),
            "--out", str(tmp / "run"), "--accelerator", "cpu", "--devices", "1"]


def test_missing_checkpoint(tmp_path: Path) -> None:
    missing = tmp_path / "nope.ckpt"
    message = one_line_error(tempens(*cache_queries(missing, tmp_path)), "cache-queries")
    assert message == f"{missing}: No such file or directory"


def test_truncated_checkpoint(base: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(base.read_bytes()[: base.stat().st_size // 2])
    message = one_line_error(tempens(*cache_queries(cut, tmp_path)), "cache-queries")
    assert message.startswith(f"{cut}: not a readable checkpoint (truncated")


@pytest.mark.parametrize("command", ["cache-queries", "train-agg", "eval-val", "diagnose-base"])
def test_a_file_that_is_no_checkpoint(base: Path, tmp_path: Path, command: str) -> None:
    """Every command that loads a base says so in one line, not torch's paragraph."""
    garbage = tmp_path / "x.ckpt"
    garbage.write_text("garbage\n")
    argv = {"cache-queries": cache_queries(garbage, tmp_path),
            "train-agg": train_agg(garbage, tmp_path / "cache", tmp_path),
            "eval-val": ["eval-val", "--variant", "50_60", "--base-ckpt", str(garbage),
                         "--cache", str(tmp_path / "cache"), "--agg-ckpts", str(garbage)],
            "diagnose-base": ["diagnose-base", "--base-ckpt", str(garbage), "--shards",
                              str(tmp_path / "shards")]}[command]
    message = one_line_error(tempens(*argv), command)
    assert message == f"{garbage}: not a checkpoint (not a torch file)"


def test_a_checkpoint_holding_other_objects(tmp_path: Path) -> None:
    odd = tmp_path / "odd.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {}, "extra": Path("somewhere")}, odd)
    message = one_line_error(tempens(*cache_queries(odd, tmp_path)), "cache-queries")
    assert message.startswith(f"{odd}: holds objects beyond tensors and plain containers (")
    assert "Unsupported global" in message and "weights_only" not in message


def test_unknown_variant(base: Path, tmp_path: Path) -> None:
    message = one_line_error(tempens(*cache_queries(base, tmp_path, "30_80")), "cache-queries")
    assert message.startswith("argument --variant: invalid choice: '30_80' (choose from '50_60'")


def test_missing_cache(base: Path, tmp_path: Path) -> None:
    message = one_line_error(tempens(*train_agg(base, tmp_path / "none", tmp_path)),
                             "train-agg")
    assert message.endswith("no query cache (run `tempens cache-queries`)")


def test_cache_of_another_base(base: Path, tmp_path: Path) -> None:
    for split in ("train", "val"):
        root = zarr.open_group(str(tmp_path / "cache" / "50_60" / f"{split}.zarr"), mode="w",
                               zarr_format=3)
        root.attrs.put({"kind": KIND, "complete": True, **provenance(
            V50_60, split, "0" * 64, tiny_base_config(V50_60).to_hparams(), "shards")})
    message = one_line_error(tempens(*train_agg(base, tmp_path / "cache", tmp_path)),
                             "train-agg")
    assert "built from other inputs: base_sha256" in message
    assert sha256_file(base) in message


def test_base_of_another_variant(base: Path, tmp_path: Path) -> None:
    message = one_line_error(tempens(*cache_queries(base, tmp_path, "40_70")), "cache-queries")
    assert "base predicts 60 steps from 50; variant 40_70 needs 70 from 40" in message


def test_debug_shows_the_traceback(tmp_path: Path) -> None:
    missing = tmp_path / "nope.ckpt"
    for proc in (tempens("--debug", *cache_queries(missing, tmp_path)),
                 tempens(*cache_queries(missing, tmp_path), "--debug"),
                 tempens(*cache_queries(missing, tmp_path), debug=True)):
        assert proc.returncode != 0
        assert "Traceback" in proc.stderr and "FileNotFoundError" in proc.stderr
        assert "tempens cache-queries: error:" not in proc.stderr


def test_exit_codes() -> None:
    assert exit_code(InputError("x")) == 2
    assert exit_code(StageError("x")) == 1
    assert exit_code(FileNotFoundError(2, "No such file", "f")) == 2
    assert exit_code(ConnectionResetError()) == 1
    # Bugs keep their traceback.
    assert exit_code(KeyError("x")) is None
    assert exit_code(ValueError("x")) is None

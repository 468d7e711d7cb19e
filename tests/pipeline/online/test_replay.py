"""``tempens replay`` on a real fixture with tiny checkpoints, and its refusals."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch
from av2_testing import FIXTURES, tiny_base_config
from PIL import Image
from shared_fixtures import require

from model.aggregation.checkpoint import init_from_base, save_aggregation
from model.aggregation.decoder import AggregationDecoder
from model.checkpoint import sha256_file
from model.qcnet.checkpoint import save_base
from model.qcnet.network import QCNet
from model.variant import V50_60
from pipeline.cli import main

SMALLEST = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A tiny random base and an ``add`` decoder recorded as trained on its queries."""
    root = tmp_path_factory.mktemp("ckpts")
    torch.manual_seed(3)
    base = QCNet(tiny_base_config(V50_60)).eval()
    base_path = save_base(base, root / "base.ckpt")
    agg = AggregationDecoder(base.config, "add", V50_60.horizon_slice(V50_60.latest_step))
    init_from_base(agg, base.decoder.state_dict())
    agg_path = save_aggregation(agg, root / "agg.ckpt", {
        "variant": V50_60.name, "base_sha256": sha256_file(base_path),
        "cache_fingerprint": "test", "val_cache_fingerprint": "test"})
    return base_path, agg_path


@pytest.fixture
def scenario() -> Path:
    path = FIXTURES / SMALLEST
    require("av2-fixtures")
    return path


def test_replay_writes_one_gif_frame_per_step(tmp_path: Path, scenario: Path,
                                              checkpoints: tuple[Path, Path],
                                              capsys: pytest.CaptureFixture[str]) -> None:
    base, agg = checkpoints
    out = tmp_path / "replay.gif"
    assert main(["replay", "--scenario", str(scenario), "--base-ckpt", str(base),
                 "--agg-ckpt", str(agg), "--first", "49", "--last", "54",
                 "--out", str(out)]) == 0
    with Image.open(out) as gif:
        assert gif.format == "GIF" and gif.n_frames == 6
        frames = []
        for index in (0, 5):
            gif.seek(index)
            frames.append(gif.convert("RGB").tobytes())
    assert frames[0] != frames[1]  # the scene moves
    stdout = capsys.readouterr().out
    assert "WARNING" not in stdout and "6 frames" in stdout


def test_replay_without_checkpoints_warns(tmp_path: Path, scenario: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "random.gif"
    # Step 0 alone: one prediction of the random `small` base.
    assert main(["replay", "--scenario", str(scenario), "--first", "0", "--last", "0",
                 "--out", str(out)]) == 0
    assert "WARNING: no --base-ckpt/--agg-ckpt: random-init" in capsys.readouterr().out
    with Image.open(out) as gif:
        assert gif.n_frames == 1


def _fails(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main(argv) == 2
    return capsys.readouterr().err


def test_replay_refuses_bad_inputs(tmp_path: Path, scenario: Path,
                                   checkpoints: tuple[Path, Path],
                                   capsys: pytest.CaptureFixture[str]) -> None:
    base, agg = checkpoints
    out = ["--out", str(tmp_path / "x.gif")]
    missing = tmp_path / "no-such-scenario"
    assert f"scenario directory {missing} does not exist" in _fails(
        ["replay", "--scenario", str(missing), *out], capsys)

    no_map = tmp_path / scenario.name
    no_map.mkdir()
    shutil.copy(scenario / f"scenario_{scenario.name}.parquet", no_map)
    assert "missing map JSON" in _fails(["replay", "--scenario", str(no_map), *out], capsys)

    assert "--agg-ckpt needs --base-ckpt" in _fails(
        ["replay", "--scenario", str(scenario), "--agg-ckpt", str(agg), *out], capsys)
    other = tmp_path / "other.ckpt"
    torch.manual_seed(4)
    save_base(QCNet(tiny_base_config(V50_60)), other)
    assert "base_sha256" in _fails(["replay", "--scenario", str(scenario), "--base-ckpt",
                                    str(other), "--agg-ckpt", str(agg), *out], capsys)
    assert "must satisfy" in _fails(["replay", "--scenario", str(scenario), "--first", "60",
                                     "--last", "50", *out], capsys)
    assert not (tmp_path / "x.gif").exists()

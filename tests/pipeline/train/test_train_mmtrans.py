"""``tempens train-base --base mmtrans`` on AV1 shards, end to end."""

from __future__ import annotations

import json

import pytest
import torch
from av1_testing import write_city_map, write_sequence

from model.base import MMTRANS
from model.checkpoint import CheckpointError
from model.errors import InputError
from model.mmtrans.checkpoint import load_mmtrans
from model.qcnet.checkpoint import load_base
from pipeline.cli import main


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("av1")
    for seq_id in range(1, 8):
        write_sequence(root / "world" / "train" / "data" / f"{seq_id}.csv")
    for seq_id in (11, 12):
        write_sequence(root / "world" / "val" / "data" / f"{seq_id}.csv")
    write_city_map(root / "world" / "map_files")
    out = root / "shards"
    assert main(["shards", "--format", "av1", "--root", str(root / "world"), "--out", str(out),
                 "--workers", "1"]) == 0
    return out


def train(shards, out, *extra):
    return main(["train-base", "--base", "mmtrans", "--variant", "av1_20_30", "--shards",
                 str(shards), "--out", str(out), "--epochs", "1", "--batch-size", "4",
                 "--max-train-windows", "8", "--accelerator", "cpu", "--devices", "1", *extra])


def test_an_mmtrans_base_trains_and_is_saved_with_its_regions(shards, tmp_path):
    assert train(shards, tmp_path / "run") == 0
    model, regions = load_mmtrans(tmp_path / "run" / "base.ckpt")
    assert regions.shape == (6, 2) and model.config.history_steps == 20
    assert model.config.future_steps == 30
    # Every training endpoint is the same hand-made one: the regions sit on it.
    assert torch.allclose(regions, regions[0].expand(6, 2), atol=1e-3)
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["recipe"]["epochs"] == 1 and len(metrics["per_epoch"]) == 1
    for name in ("val_minFDE", "val_minFDE1", "val_MR", "val_effective_modes"):
        assert name in metrics["per_epoch"][0], name
    ckpt = torch.load(tmp_path / "run" / "base.ckpt", weights_only=True)
    assert ckpt["hyper_parameters"]["base"] == MMTRANS
    with pytest.raises(CheckpointError, match="its base is mmtrans"):
        load_base(tmp_path / "run" / "base.ckpt")


def test_qcnet_overrides_are_refused_for_mmtrans(shards, tmp_path):
    with pytest.raises(InputError, match="--set changes QCNet hyperparameters"):
        train(shards, tmp_path / "run", "--set", "hidden_dim=32")


def test_too_few_training_scenarios_for_the_regions(tmp_path):
    root = tmp_path / "world"
    for seq_id in (1, 2):
        write_sequence(root / "train" / "data" / f"{seq_id}.csv")
        write_sequence(root / "val" / "data" / f"{seq_id + 10}.csv")
    write_city_map(root / "map_files")
    assert main(["shards", "--format", "av1", "--root", str(root), "--out",
                 str(tmp_path / "shards"), "--workers", "1"]) == 0
    with pytest.raises(InputError, match="2 scenarios with a full standard window cannot "
                                         "make 6 training regions"):
        train(tmp_path / "shards", tmp_path / "run")

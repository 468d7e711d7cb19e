"""mmTransformer checkpoints and the base kind of a checkpoint."""

from __future__ import annotations

import pytest
import torch

from model.checkpoint import CheckpointError, write_checkpoint
from model.mmtrans.checkpoint import load_mmtrans, save_mmtrans
from model.mmtrans.config import MMTransConfig
from model.mmtrans.mmtransformer import MMTransformer
from model.qcnet.checkpoint import load_base, read_base_config, save_base
from model.qcnet.config import QCNetConfig
from model.qcnet.network import QCNet

SMALL = MMTransConfig(hidden_dim=32, ff_dim=64, position_dim=16, summary_dim=32, head_dim=32,
                      subgraph_width=8)
REGIONS = torch.tensor([[30.0, 0.0], [20.0, 10.0], [20.0, -10.0]])


def test_round_trip_keeps_weights_config_and_regions(tmp_path):
    torch.manual_seed(0)
    model = MMTransformer(SMALL)
    path = save_mmtrans(model, REGIONS, tmp_path / "base.ckpt", {"seed": 7})
    loaded, regions = load_mmtrans(path)
    assert loaded.config == SMALL and torch.equal(regions, REGIONS)
    for key, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    # A QCNet stage given it says what it is, in one line, before building anything.
    for load in (load_base, read_base_config):
        with pytest.raises(CheckpointError, match="its base is mmtrans; this command runs "
                                                  "QCNet bases"):
            load(path)


def test_a_qcnet_checkpoint_is_a_qcnet_base(tmp_path):
    config = QCNetConfig(hidden_dim=16, num_freq_bands=4, num_map_layers=1, num_agent_layers=1,
                         num_dec_layers=1, num_heads=2, head_dim=8)
    path = save_base(QCNet(config), tmp_path / "q.ckpt")
    assert isinstance(load_base(path), QCNet)
    with pytest.raises(CheckpointError, match="its base is qcnet, not mmtrans"):
        load_mmtrans(path)


def test_bad_checkpoints_are_refused(tmp_path):
    model = MMTransformer(SMALL)
    hparams = {"base": "mmtrans", "regions": [[1.0, 2.0]] * 4}
    path = write_checkpoint(model, {**hparams, **{k: getattr(SMALL, k) for k in
                                                  ("hidden_dim", "ff_dim", "position_dim",
                                                   "summary_dim", "head_dim",
                                                   "subgraph_width")}}, tmp_path / "r.ckpt")
    with pytest.raises(CheckpointError, match="do not fit 6 proposals"):
        load_mmtrans(path)
    with pytest.raises(ValueError, match=r"\['hidden_dim'\] would override"):
        save_mmtrans(model, REGIONS, tmp_path / "w.ckpt", {"hidden_dim": 64})
    good = save_mmtrans(model, REGIONS, tmp_path / "g.ckpt")
    ckpt = torch.load(good, weights_only=True)
    ckpt["hyper_parameters"]["hidden_dim"] = 64  # weights of another width
    torch.save(ckpt, tmp_path / "w.ckpt")
    with pytest.raises(CheckpointError, match="shape mismatches"):
        load_mmtrans(tmp_path / "w.ckpt")
    odd = write_checkpoint(model, {"base": "lanegcn"}, tmp_path / "o.ckpt")
    for load in (load_base, load_mmtrans):
        with pytest.raises(CheckpointError, match="unknown base 'lanegcn'"):
            load(odd)

"""Checkpoint loading is strict and saving keeps the reference layout."""

from __future__ import annotations

import hashlib

import pytest
import torch
from qcnet_testing import CHECKPOINT, PARITY_DIR
from shared_fixtures import require

from model.checkpoint import CheckpointError, sha256_file
from model.qcnet.checkpoint import load_base, save_base
from model.qcnet.config import QCNetConfig
from model.qcnet.network import QCNet
from model.variant import V40_70, V50_60

ALIASED_LAYERS = (
    "encoder.map_encoder.pl2pl_layers.0",
    "encoder.agent_encoder.t_attn_layers.0",
    "encoder.agent_encoder.t_attn_layers.1",
    "encoder.agent_encoder.a2a_attn_layers.0",
    "encoder.agent_encoder.a2a_attn_layers.1",
    "decoder.m2m_propose_attn_layer",
    "decoder.m2m_refine_attn_layer",
)


@pytest.fixture(scope="module")
def reference_ckpt():
    require("qcnet-parity")
    return torch.load(CHECKPOINT, weights_only=True)


def read_listing():
    rows = []
    for line in (PARITY_DIR / "state_dict_keys.tsv").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        key, shape, _ = line.split("\t")
        rows.append((key, tuple(int(x) for x in shape.strip("()").split(",") if x.strip())))
    return rows


def test_state_dict_listing_and_parameter_count(reference_ckpt):
    model = QCNet(QCNetConfig())
    listing = [(k, tuple(v.shape)) for k, v in model.state_dict().items()]
    assert listing == read_listing()
    assert len(listing) == 949
    assert sum(p.numel() for p in model.parameters()) == 7_660_673
    for layer in ALIASED_LAYERS:
        module = model.get_submodule(layer)
        assert module.attn_prenorm_x_dst is module.attn_prenorm_x_src


def test_reference_checkpoint_loads_strictly(reference_model, reference_ckpt):
    assert reference_model.config == QCNetConfig.for_variant(V50_60)
    for key, value in reference_model.state_dict().items():
        assert torch.equal(value, reference_ckpt["state_dict"][key]), key


def write(tmp_path, state_dict, hparams, name="x.ckpt"):
    path = tmp_path / name
    torch.save({"state_dict": state_dict, "hyper_parameters": hparams}, path)
    return path


def test_missing_key_is_named(tmp_path, reference_ckpt):
    state = dict(reference_ckpt["state_dict"])
    del state["decoder.to_pi.mlp.3.bias"]
    path = write(tmp_path, state, reference_ckpt["hyper_parameters"])
    with pytest.raises(CheckpointError, match=r"missing keys: decoder\.to_pi\.mlp\.3\.bias"):
        load_base(path)


def test_unexpected_key_is_named(tmp_path, reference_ckpt):
    state = dict(reference_ckpt["state_dict"])
    state["decoder.extra_head.weight"] = torch.zeros(3)
    path = write(tmp_path, state, reference_ckpt["hyper_parameters"])
    with pytest.raises(CheckpointError, match=r"unexpected keys: decoder\.extra_head\.weight"):
        load_base(path)


def test_shape_mismatch_is_named(tmp_path, reference_ckpt):
    hparams = dict(reference_ckpt["hyper_parameters"], num_future_steps=30)
    path = write(tmp_path, reference_ckpt["state_dict"], hparams)
    with pytest.raises(CheckpointError, match=r"shape mismatches.*to_loc_propose_pos\.mlp\.3"):
        load_base(path)


def test_wrong_hyperparameters_are_named(tmp_path, reference_ckpt):
    with pytest.raises(CheckpointError, match=r"num_historical_steps=50 \(expected 40\)"):
        load_base(CHECKPOINT, expected=QCNetConfig.for_variant(V40_70))
    # Optimiser settings are not part of the architecture.
    load_base(CHECKPOINT, expected=QCNetConfig(lr=1e-3))


def test_not_a_checkpoint(tmp_path):
    path = tmp_path / "bad.ckpt"
    torch.save({"weights": {}}, path)
    with pytest.raises(CheckpointError, match="state_dict"):
        load_base(path)
    assert issubclass(CheckpointError, ValueError)


def test_differing_aliases_are_rejected(tmp_path, reference_ckpt):
    state = dict(reference_ckpt["state_dict"])
    key = "decoder.m2m_refine_attn_layer.attn_prenorm_x_dst.bias"
    state[key] = state[key] + 1
    path = write(tmp_path, state, reference_ckpt["hyper_parameters"])
    with pytest.raises(CheckpointError, match="aliased"):
        load_base(path)


def test_save_round_trip_keeps_layout(tmp_path):
    config = QCNetConfig.for_variant(V40_70, size="small")
    model = QCNet(config)
    path = save_base(model, tmp_path / "sub" / "small.ckpt", extra_hparams={"seed": 7})
    raw = torch.load(path, weights_only=True)
    assert set(raw) == {"state_dict", "hyper_parameters"}
    assert raw["hyper_parameters"]["seed"] == 7
    assert raw["hyper_parameters"]["num_recurrent_steps"] == 5
    assert list(raw["state_dict"]) == list(model.state_dict())
    loaded = load_base(path, expected=config)
    assert loaded.config.extra == {"seed": 7}
    for key, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value)
    with pytest.raises(ValueError, match="contradicts"):
        save_base(model, tmp_path / "y.ckpt", extra_hparams={"hidden_dim": 3})


def test_sha256_file(tmp_path):
    path = tmp_path / "blob"
    path.write_bytes(b"tempens" * 1000)
    assert sha256_file(path, chunk_bytes=100) == hashlib.sha256(b"tempens" * 1000).hexdigest()

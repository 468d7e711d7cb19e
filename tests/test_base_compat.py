"""A base that does not fit the variant is refused by every command, up front.

Each command gets a 50/60 base for variant 40_70. The refusal must come within seconds and
before any forward: the model modules' forwards are tripwires, and the inputs the command
would open after the check (shards, caches, a scheduler) do not exist.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import pytest
import torch
from av2_testing import FIXTURES, tiny_base_config
from shared_fixtures import require

from model.aggregation.checkpoint import (
    init_from_base,
    load_aggregation,
    save_aggregation,
)
from model.aggregation.decoder import AggregationDecoder
from model.checkpoint import BaseMismatchError, sha256_file
from model.qcnet.checkpoint import check_base_variant, save_base
from model.qcnet.modules.decoder import QCNetDecoder
from model.qcnet.modules.encoder import QCNetEncoder
from model.qcnet.network import QCNet
from model.variant import V40_70, V50_60
from pipeline.cli import main

MISMATCH = "base predicts 60 steps from 50; variant 40_70 needs 70 from 40"
#: Nothing listens there: a command that got as far as its cluster would fail differently.
NO_SCHEDULER = "tcp://127.0.0.1:9"


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("compat")
    torch.manual_seed(0)
    base50 = QCNet(tiny_base_config(V50_60)).eval()
    out = {"base50": save_base(base50, root / "base50.ckpt")}
    torch.manual_seed(1)
    out["base40"] = save_base(QCNet(tiny_base_config(V40_70)), root / "base40.ckpt")
    agg = AggregationDecoder(base50.config, "add", V50_60.horizon_slice(V50_60.latest_step))
    init_from_base(agg, base50.decoder.state_dict())
    out["agg50"] = save_aggregation(agg, root / "agg50.ckpt", {
        "variant": V50_60.name, "base_sha256": sha256_file(out["base50"]),
        "cache_fingerprint": "test", "val_cache_fingerprint": "test"})
    return out


@pytest.fixture
def no_forward(monkeypatch: pytest.MonkeyPatch) -> None:
    def tripwire(*args, **kwargs):
        raise AssertionError("a model forward ran before the compatibility check")

    for module in (QCNetEncoder, QCNetDecoder, AggregationDecoder):
        monkeypatch.setattr(module, "forward", tripwire)


def refused(argv: list[str], match: str = MISMATCH) -> None:
    start = time.perf_counter()
    with pytest.raises(BaseMismatchError, match=match):
        main(argv)
    assert time.perf_counter() - start < 15


def test_check_names_both_sides() -> None:
    check_base_variant(tiny_base_config(V40_70), V40_70, "b.ckpt")
    with pytest.raises(BaseMismatchError) as err:
        check_base_variant(tiny_base_config(V50_60), V40_70, "b.ckpt")
    message = str(err.value)
    assert message.startswith(f"b.ckpt: {MISMATCH}")
    assert "3 recurrent steps do not divide variant 40_70's 70 predicted steps" in message
    few_modes = dataclasses.replace(tiny_base_config(V40_70), num_modes=3)
    with pytest.raises(BaseMismatchError, match="predicts 3 modes; variant 40_70 needs 6"):
        check_base_variant(few_modes, V40_70, "b.ckpt")


def test_aggregation_checked_against_base_and_variant(ckpts: dict[str, Path]) -> None:
    _, card = load_aggregation(ckpts["agg50"])
    card.check_fits(tiny_base_config(V50_60), V50_60, "agg.ckpt")
    with pytest.raises(BaseMismatchError, match="trained for variant 50_60.*runs variant 40_70"):
        card.check_fits(tiny_base_config(V40_70), V40_70, "agg.ckpt")
    wider = dataclasses.replace(tiny_base_config(V50_60), hidden_dim=32)
    with pytest.raises(BaseMismatchError, match="hidden_dim=16 \\(base has 32\\)"):
        card.check_fits(wider, V50_60, "agg.ckpt")
    wrong = dataclasses.replace(card, variant="40_70")
    with pytest.raises(BaseMismatchError, match="decoder's base predicts 60 steps from 50"):
        wrong.check_fits(tiny_base_config(V40_70), V40_70, "agg.ckpt")


def test_cache_queries(ckpts, tmp_path, no_forward) -> None:
    refused(["cache-queries", "--variant", "40_70", "--split", "val", "--base-ckpt",
             str(ckpts["base50"]), "--shards", str(tmp_path / "none"), "--out",
             str(tmp_path / "cache"), "--scheduler", NO_SCHEDULER])
    assert not (tmp_path / "cache").exists()


def test_cache_ensemble(ckpts, tmp_path, no_forward) -> None:
    # The fitting member first: its plan would fail on the missing shards.
    refused(["cache-ensemble", "--base-ckpts", str(ckpts["base40"]), str(ckpts["base50"]),
             "--out", str(tmp_path / "ens"), "--splits", "val", "--scheduler", NO_SCHEDULER,
             "--", "--variant", "40_70", "--shards", str(tmp_path / "none")])
    assert not (tmp_path / "ens").exists()


def test_train_agg(ckpts, tmp_path, no_forward) -> None:
    refused(["train-agg", "--variant", "40_70", "--base-ckpt", str(ckpts["base50"]),
             "--cache", str(tmp_path / "none"), "--out", str(tmp_path / "run"),
             "--accelerator", "cpu", "--devices", "1"])


def test_eval_val(ckpts, tmp_path, no_forward) -> None:
    refused(["eval-val", "--variant", "40_70", "--base-ckpt", str(ckpts["base50"]),
             "--agg-ckpts", str(ckpts["agg50"]), "--cache", str(tmp_path / "none"),
             "--shards", str(tmp_path / "none"), "--out", str(tmp_path / "reports")])


def test_submit(ckpts, tmp_path, no_forward) -> None:
    refused(["submit", "--variant", "40_70", "--base-ckpt", str(ckpts["base50"]),
             "--agg-ckpt", str(ckpts["agg50"]), "--cache", str(tmp_path / "none"),
             "--shards", str(tmp_path / "none"), "--out", str(tmp_path / "s.parquet")])


def test_replay(ckpts, tmp_path, no_forward, capsys) -> None:
    scenario = FIXTURES / "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
    require("av2-fixtures")
    out = tmp_path / "r.gif"
    start = time.perf_counter()
    assert main(["replay", "--scenario", str(scenario), "--variant", "40_70", "--base-ckpt",
                 str(ckpts["base50"]), "--out", str(out)]) == 2
    assert time.perf_counter() - start < 15
    assert MISMATCH in capsys.readouterr().err
    assert not out.exists()


def test_bench_online(ckpts, tmp_path, no_forward) -> None:
    refused(["bench-online", "--variant", "40_70", "--base-ckpt", str(ckpts["base50"]),
             "--scenarios", "--out", str(tmp_path / "online.json")])
    assert not (tmp_path / "online.json").exists()

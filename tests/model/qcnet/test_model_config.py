"""QCNetConfig: reference names, variants and sizes."""

from __future__ import annotations

import pytest

from model.qcnet.config import QCNetConfig
from model.variant import V40_70, V50_60

REFERENCE_HPARAMS = {
    "dataset": "argoverse_v2", "input_dim": 2, "hidden_dim": 128, "output_dim": 2,
    "output_head": False, "num_historical_steps": 50, "num_future_steps": 60, "num_modes": 6,
    "num_recurrent_steps": 3, "num_freq_bands": 64, "num_map_layers": 1,
    "num_agent_layers": 2, "num_dec_layers": 2, "num_heads": 8, "head_dim": 16,
    "dropout": 0.1, "pl2pl_radius": 150, "time_span": 10, "pl2a_radius": 50,
    "a2a_radius": 50, "num_t2m_steps": 30, "pl2m_radius": 150, "a2m_radius": 150,
    "lr": 0.0005, "weight_decay": 0.0001, "T_max": 64,
}


def test_reference_hparams_round_trip():
    config = QCNetConfig.from_hparams(REFERENCE_HPARAMS)
    assert config == QCNetConfig()
    assert config.to_hparams() == REFERENCE_HPARAMS


def test_unknown_keys_are_kept_but_not_compared():
    config = QCNetConfig.from_hparams({**REFERENCE_HPARAMS, "seed": 3})
    assert config.extra == {"seed": 3}
    assert config == QCNetConfig()
    assert config.to_hparams()["seed"] == 3


def test_variants():
    assert QCNetConfig.for_variant(V50_60) == QCNetConfig()
    full = QCNetConfig.for_variant(V40_70)
    assert (full.num_historical_steps, full.num_future_steps, full.num_recurrent_steps) == (
        40, 70, 5,
    )
    assert full.hidden_dim == 128
    small = QCNetConfig.for_variant(V40_70, size="small")
    assert small.num_future_steps == 70 and small.hidden_dim < full.hidden_dim
    with pytest.raises(ValueError, match="size"):
        QCNetConfig.for_variant(V50_60, size="huge")


def test_invalid_recurrent_steps_rejected():
    with pytest.raises(ValueError, match="must divide"):
        QCNetConfig(num_future_steps=70, num_recurrent_steps=3)


def test_differences_ignore_optimiser_unless_asked():
    a, b = QCNetConfig(), QCNetConfig(lr=1.0, num_modes=4)
    assert a.differences(b) == ["num_modes"]
    assert a.differences(b, include_optim=True) == ["num_modes", "lr"]


def test_none_spans_mean_all_history_steps():
    config = QCNetConfig(time_span=None, num_t2m_steps=None, num_historical_steps=40)
    assert (config.span, config.t2m_steps) == (40, 40)


def test_overrides_change_only_settable_fields():
    small = QCNetConfig.for_variant(V50_60, "small")
    changed = small.with_overrides(["pl2a_radius=35", "num_freq_bands=12", "time_span=None",
                                    "dropout=0.2"])
    assert (changed.pl2a_radius, changed.num_freq_bands, changed.time_span, changed.dropout) == (
        35.0, 12, None, 0.2)
    assert changed.differences(small) == ["num_freq_bands", "dropout", "time_span",
                                          "pl2a_radius"]
    assert small.with_overrides([]) == small


@pytest.mark.parametrize("item, message", [
    ("num_future_steps=70", "NAME one of"),  # the variant's
    ("lr=1", "NAME one of"),  # its own option
    ("hidden=64", "NAME one of"),
    ("hidden_dim", "NAME=VALUE"),
    ("hidden_dim=wide", "must be int"),
    ("num_recurrent_steps=7", "must divide"),
])
def test_bad_overrides_are_refused(item, message):
    with pytest.raises(ValueError, match=message):
        QCNetConfig.for_variant(V50_60, "small").with_overrides([item])

"""Agent-encoder edge construction against brute force."""

from __future__ import annotations

import torch

from model.qcnet.modules.agent_encoder import temporal_edges


def test_temporal_edges_match_brute_force():
    g = torch.Generator().manual_seed(0)
    mask = torch.rand(5, 17, generator=g) > 0.3
    span = 4
    edges = temporal_edges(mask, span)
    expected = sorted(
        (a * 17 + s, a * 17 + t)
        for a in range(5)
        for t in range(17)
        for s in range(17)
        if 0 < t - s <= span and mask[a, s] and mask[a, t]
    )
    assert sorted(map(tuple, edges.t().tolist())) == expected


def test_skipping_steps_outside_the_receptive_field_changes_no_output(features, monkeypatch):
    from qcnet_testing import AUSTIN

    from model.qcnet.batch import collate
    from model.qcnet.config import QCNetConfig
    from model.qcnet.network import QCNet
    from model.variant import V50_60

    config = QCNetConfig.for_variant(V50_60, "small")
    first = config.first_encoded_step
    assert first == V50_60.num_historical_steps - config.t2m_steps - config.span > 0
    assert QCNetConfig.for_variant(V50_60, "full").first_encoded_step == 0

    torch.manual_seed(0)
    model = QCNet(config).eval()
    batch = collate([features(AUSTIN)])
    with torch.inference_mode():
        trimmed = model(batch)
        monkeypatch.setattr(QCNetConfig, "first_encoded_step", property(lambda self: 0))
        whole = model(batch)
    assert torch.count_nonzero(trimmed["x_a"][:, :first]) == 0
    # Equal up to float summation order (the parity tolerance).
    read = slice(config.num_historical_steps - config.t2m_steps, None)
    torch.testing.assert_close(trimmed["x_a"][:, read], whole["x_a"][:, read],
                               atol=1e-4, rtol=1e-4)
    for key in ("mode_queries", "loc_propose", "scale_propose", "loc_refine", "scale_refine",
                "pi"):
        torch.testing.assert_close(trimmed[key], whole[key], atol=1e-4, rtol=1e-4)
    # Encoding one step fewer than the receptive field does change the outputs.
    monkeypatch.setattr(QCNetConfig, "first_encoded_step", property(lambda self: first + 1))
    with torch.inference_mode():
        short = model(batch)
    assert not torch.allclose(short["loc_refine"], whole["loc_refine"], atol=1e-3)

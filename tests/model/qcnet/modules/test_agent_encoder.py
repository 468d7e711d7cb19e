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


def test_the_restart_plan_of_the_reference_configurations():
    from model.qcnet.config import QCNetConfig
    from model.qcnet.frames import restart_plan
    from model.variant import V40_70, V50_60

    # 50/60: one agent-step per layer (the embedding of step 0, then steps 10 and 20);
    # 40/70: the 11 decoder steps 10-20 need layer 1 at steps 0-10.
    assert restart_plan(QCNetConfig.for_variant(V50_60, "full")) == [
        range(0, 1), range(10, 11), range(20, 21)]
    assert restart_plan(QCNetConfig.for_variant(V40_70, "full")) == [
        range(0, 1), range(0, 11), range(10, 21)]
    assert not any(restart_plan(QCNetConfig.for_variant(V50_60, "small")))


def test_restart_recomputes_the_planned_steps_and_takes_the_rest_as_given(features):
    """Fed every layer's output of the window itself, with the planned steps spoiled,
    ``restart`` gives the forward's output at the last layer's planned steps; everywhere
    else it returns what it was given, and what it reads of an unplanned step is the given
    value, not one it computes."""
    import dataclasses

    from qcnet_testing import AUSTIN

    from model.qcnet.batch import collate
    from model.qcnet.config import QCNetConfig
    from model.qcnet.network import QCNet
    from model.variant import V50_60

    config = dataclasses.replace(QCNetConfig.for_variant(V50_60, "small"), num_agent_layers=2,
                                 time_span=5)
    torch.manual_seed(0)
    encoder = QCNet(config).eval().encoder
    batch = collate([features(AUSTIN)])
    # Layer 2 at 4-7 reads layer 1 at 0-7, of which 2-5 are planned; those read the
    # embeddings at 0-5, of which 0-2 are planned.
    plan = [range(0, 3), range(2, 6), range(4, 8)]
    with torch.inference_mode():
        x_pl = encoder.map_encoder(batch)
        layers = encoder.agent_encoder(batch, x_pl, first=0, every_layer=True)
        given = [x.clone() for x in layers]
        for x, steps in zip(given, plan, strict=True):
            x[:, steps.start:steps.stop] = 9.0
        given[-1][:, 20] = 5.0
        out = encoder.agent_encoder.restart(batch, x_pl, given, plan, history=50, first=0)
        given[1][:, 7] += 1.0  # an unplanned step the last layer reads
        moved = encoder.agent_encoder.restart(batch, x_pl, given, plan, history=50, first=0)
    torch.testing.assert_close(out[:, 4:8], layers[-1][:, 4:8], atol=1e-5, rtol=1e-5)
    assert torch.equal(out[:, 20], torch.full_like(out[:, 20], 5.0))
    assert torch.equal(out[:, 8:20], layers[-1][:, 8:20])
    assert not torch.allclose(moved[:, 7], out[:, 7], atol=1e-3)

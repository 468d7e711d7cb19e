"""QCNet beyond parity: variants, the small size, training and the split decoder."""

from __future__ import annotations

import torch
from qcnet_testing import AUSTIN

from model.qcnet.batch import collate
from model.qcnet.config import QCNetConfig
from model.qcnet.losses import qcnet_loss
from model.qcnet.network import QCNet
from model.variant import V40_70, V50_60


def test_v40_70_full_builds_and_runs_on_a_fixture_window(features):
    config = QCNetConfig.for_variant(V40_70, size="full")
    torch.manual_seed(0)
    model = QCNet(config).eval()
    assert model.decoder.to_loc_propose_pos.mlp[3].out_features == 2 * 70 // 5
    # The fixture's 110 steps are also a 40/70 window (current step 39).
    scene = features(AUSTIN)
    batch = collate([scene])
    with torch.no_grad():
        out = model(batch)
    num_agents = len(scene["agent__id"])
    assert out["x_a"].shape == (num_agents, 40, 128)
    assert out["loc_refine"].shape == (num_agents, 6, 70, 2)
    assert out["pi"].shape == (num_agents, 6)
    assert all(torch.isfinite(v).all() for v in out.values())
    # Scales grow along the horizon (cumulative sums of positive terms).
    assert torch.all(out["scale_propose"].diff(dim=2) > 0)


def test_small_config_trains(make_scene):
    config = QCNetConfig.for_variant(V50_60, size="small")
    torch.manual_seed(0)
    model = QCNet(config).train()
    # Dense enough that some agents meet within the small a2a radius at the encoded steps.
    batch = collate([make_scene(s, 24, 10, 110, 50) for s in range(2)])
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(3):
        optimizer.zero_grad()
        loss = qcnet_loss(model(batch), batch, config)
        loss["total"].backward()
        optimizer.step()
        losses.append(loss["total"].item())
    assert all(torch.isfinite(torch.tensor(losses)))
    assert losses[-1] < losses[0]
    unused = [n for n, p in model.named_parameters() if p.grad is None]
    assert unused == []

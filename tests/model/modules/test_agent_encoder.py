"""Agent-encoder edge construction against brute force."""

from __future__ import annotations

import torch

from model.modules.agent_encoder import temporal_edges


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

"""Radius graphs and scatter ops against brute-force references."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import model.qcnet.graph as graph
from model.qcnet.graph import (
    coalesce_max,
    radius_graph,
    radius_search,
    segment_softmax,
)


def brute_force(pos_q, group_q, pos_c, group_c, radius, cap, exclude=None):
    """Pairs (cand, query): same group, strict float32 d^2 < r^2, lowest indices first."""
    pairs = []
    r2 = np.float32(radius) * np.float32(radius)
    for q in range(len(pos_q)):
        hits = []
        for c in range(len(pos_c)):
            if group_q[q] != group_c[c] or (exclude is not None and exclude[q] == c):
                continue
            dx = np.float32(pos_c[c, 0] - pos_q[q, 0])
            dy = np.float32(pos_c[c, 1] - pos_q[q, 1])
            if np.float32(dx * dx + dy * dy) < r2:
                hits.append(c)
        pairs += [(c, q) for c in hits[:cap]]
    return sorted(pairs)


def as_pairs(cand, query):
    return sorted(zip(cand.tolist(), query.tolist(), strict=True))


def random_points(rng, n, groups, extent=10.0):
    pos = rng.uniform(-extent, extent, (n, 2)).astype(np.float32)
    return pos, rng.integers(0, groups, n)


@pytest.mark.parametrize("seed", [0, 1])
def test_radius_search_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    pos_q, grp_q = random_points(rng, 60, 3)
    pos_c, grp_c = random_points(rng, 80, 3)
    cand, query = radius_search(
        torch.from_numpy(pos_q), torch.from_numpy(grp_q), torch.from_numpy(pos_c),
        torch.from_numpy(grp_c), 3, 4.0, 5,
    )
    assert as_pairs(cand, query) == brute_force(pos_q, grp_q, pos_c, grp_c, 4.0, 5)


def test_radius_is_strict():
    pos = torch.tensor([[0.0, 0.0], [3.0, 4.0], [2.9, 4.0]])
    edges = radius_graph(pos, torch.zeros(3, dtype=torch.long), 1, 5.0)
    pairs = set(map(tuple, edges.t().tolist()))
    assert (1, 0) not in pairs and (0, 1) not in pairs  # exactly 5 m apart
    assert (2, 0) in pairs and (0, 2) in pairs


def test_cap_keeps_lowest_indices_per_destination():
    rng = np.random.default_rng(2)
    n = 420
    pos = rng.uniform(-1, 1, (n, 2)).astype(np.float32)  # all within 3 m of each other
    edges = radius_graph(torch.from_numpy(pos), torch.zeros(n, dtype=torch.long), 1, 3.0)
    src, dst = edges
    counts = torch.bincount(dst, minlength=n)
    assert torch.all(counts == graph.MAX_NEIGHBORS)
    for i in (0, 150, 419):
        expected = [j for j in range(n) if j != i][: graph.MAX_NEIGHBORS]
        assert sorted(src[dst == i].tolist()) == expected


def test_cap_against_brute_force_with_exclusion_and_groups():
    rng = np.random.default_rng(3)
    pos, grp = random_points(rng, 90, 2, extent=2.0)
    exclude = np.arange(90)
    cand, query = radius_search(
        torch.from_numpy(pos), torch.from_numpy(grp), torch.from_numpy(pos),
        torch.from_numpy(grp), 2, 2.5, 7, torch.from_numpy(exclude),
    )
    assert as_pairs(cand, query) == brute_force(pos, grp, pos, grp, 2.5, 7, exclude)


def test_groups_never_mix():
    pos = torch.zeros(6, 2)  # all coincident
    group = torch.tensor([0, 0, 1, 1, 2, 2])
    src, dst = radius_graph(pos, group, 3, 1.0)
    assert torch.equal(group[src], group[dst])
    assert src.numel() == 6


def test_deterministic_and_chunking_invariant(monkeypatch):
    rng = np.random.default_rng(4)
    pos, grp = random_points(rng, 500, 7)
    args = (torch.from_numpy(pos), torch.from_numpy(grp), 7, 3.0)
    first = radius_graph(*args)
    assert torch.equal(first, radius_graph(*args))
    monkeypatch.setattr(graph, "_PAIRS_PER_CHUNK", 1000)
    assert torch.equal(first, radius_graph(*args))


def test_empty_inputs():
    empty = torch.zeros(0, 2)
    cand, query = radius_search(
        empty, torch.zeros(0, dtype=torch.long), torch.ones(3, 2),
        torch.zeros(3, dtype=torch.long), 1, 5.0,
    )
    assert cand.numel() == 0 and query.numel() == 0


def test_segment_softmax():
    rng = np.random.default_rng(5)
    scores = torch.from_numpy(rng.normal(size=(50, 3)).astype(np.float32)) * 10
    index = torch.from_numpy(rng.integers(0, 8, 50))
    out = segment_softmax(scores, index, 10)
    for seg in range(10):
        sel = index == seg
        if sel.any():
            torch.testing.assert_close(out[sel], torch.softmax(scores[sel], dim=0))


def test_coalesce_keeps_maximum_type():
    edges = torch.tensor([[0, 1, 0, 2, 1], [1, 0, 1, 0, 0]])
    types = torch.tensor([0, 3, 2, 1, 0])
    merged, merged_types = coalesce_max(edges, types, 3)
    assert merged.tolist() == [[0, 1, 2], [1, 0, 0]]
    assert merged_types.tolist() == [2, 3, 1]

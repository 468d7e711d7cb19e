"""The training loop's batched metrics: mode coverage and the collapse rule."""

from __future__ import annotations

import math

import pytest
import torch

from model.metrics import (
    collapse_flag,
    displacement_metrics,
    effective_modes,
    mode_coverage,
    win_shares,
)


def straight(ends: list[tuple[float, float]], steps: int = 4) -> torch.Tensor:
    """One agent's modes [1, K, steps, 2], each a straight line from the origin to its end."""
    frac = torch.arange(1, steps + 1, dtype=torch.float64)[:, None] / steps
    return torch.stack([frac * torch.tensor(e, dtype=torch.float64) for e in ends])[None]


def test_coverage_reads_the_top_mode_the_spread_and_the_winner():
    loc = straight([(10.0, 0.0), (0.0, 10.0), (10.0, 3.0)])
    pi = torch.tensor([[0.0, 2.0, 1.0]])  # mode 1 is the most likely
    target = straight([(10.0, 2.0)])[:, 0]
    mask = torch.ones(1, 4, dtype=torch.bool)
    out = mode_coverage(loc, pi, target, mask)
    assert out["minFDE1"].item() == pytest.approx(math.hypot(10, 8))
    assert out["winner"].item() == 2
    pairs = [math.hypot(10, 10), 3.0, math.hypot(10, 7)]
    assert out["spread"].item() == pytest.approx(sum(pairs) / 3)
    assert displacement_metrics(loc, pi, target, mask)["minFDE"].item() == pytest.approx(1.0)


def test_coverage_reads_each_agents_last_valid_step():
    loc = straight([(8.0, 0.0), (0.0, 8.0)])  # at step 2 of 4 the modes are at half way
    target = straight([(8.0, 0.0)])[:, 0]
    mask = torch.tensor([[True, True, False, False]])
    out = mode_coverage(loc, torch.zeros(1, 2), target, mask)
    assert out["spread"].item() == pytest.approx(math.hypot(4, 4))


def test_win_shares_and_the_effective_number_of_modes():
    shares = win_shares(torch.tensor([0, 0, 1, 3]), 6)
    assert shares.tolist() == [0.5, 0.25, 0.0, 0.25, 0.0, 0.0]
    assert effective_modes(torch.full((6,), 1 / 6)) == pytest.approx(6)
    assert effective_modes(torch.tensor([1.0, 0, 0, 0, 0, 0])) == pytest.approx(1)


@pytest.mark.parametrize("fde6, fde1, shares, collapsed", [
    (3.9, 13.5, [1 / 6] * 6, False),  # a base that spreads: the demo's good one
    (8.3, 14.0, [1 / 6] * 6, True),  # the 6 modes add little over the top one
    (3.9, 13.5, [0.9, 0.02, 0.02, 0.02, 0.02, 0.02], True),  # one mode wins nearly always
])
def test_the_collapse_rule(fde6, fde1, shares, collapsed):
    flag = collapse_flag(fde6, fde1, torch.tensor(shares, dtype=torch.float64))
    assert flag["collapsed"] is collapsed
    assert flag["fde6_over_fde1"] == pytest.approx(fde6 / fde1)

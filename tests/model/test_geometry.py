"""The two float32 pitfalls of spec section 9: zero-vector angles and the wrap at +pi."""

from __future__ import annotations

import math

import numpy as np
import torch

from model.geometry import angle_between, norm2d, unit_vector, wrap_angle


def test_zero_neighbour_vector_gives_zero_angle_in_every_quadrant():
    ctr = torch.tensor([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0], [-0.3, -2.0]])
    nbr = torch.zeros_like(ctr)
    assert torch.equal(angle_between(ctr, nbr), torch.zeros(5))
    # The naive dot product yields -0 for third-quadrant centres and hence +pi.
    naive = torch.atan2(
        ctr[:, 0] * nbr[:, 1] - ctr[:, 1] * nbr[:, 0], ctr[:, 0] * nbr[:, 0] + ctr[:, 1] * nbr[:, 1]
    )
    assert abs(naive[2].item() - math.pi) < 1e-6


def test_angle_between_matches_reduction_sum_and_known_values():
    rng = np.random.default_rng(0)
    ctr = torch.from_numpy(rng.normal(size=(1000, 2)).astype(np.float32))
    nbr = torch.from_numpy(rng.normal(size=(1000, 2)).astype(np.float32))
    reference = torch.atan2(
        ctr[:, 0] * nbr[:, 1] - ctr[:, 1] * nbr[:, 0], (ctr * nbr).sum(dim=-1)
    )
    assert torch.equal(angle_between(ctr, nbr), reference)
    quarter = angle_between(torch.tensor([1.0, 0.0]), torch.tensor([0.0, 2.0]))
    assert math.isclose(quarter.item(), math.pi / 2, rel_tol=1e-6)


def test_wrap_of_plus_pi_is_minus_pi_in_float32():
    pi32 = torch.tensor([math.pi], dtype=torch.float32)
    wrapped = wrap_angle(pi32)
    assert wrapped.dtype == torch.float32
    assert wrapped.item() == torch.tensor(-math.pi, dtype=torch.float32).item()
    assert wrap_angle(-pi32).item() == wrapped.item()


def test_wrap_matches_floored_mod_formula():
    rng = np.random.default_rng(1)
    angles = rng.uniform(-20, 20, 10000).astype(np.float32)
    pi, two_pi = np.float32(math.pi), np.float32(2 * math.pi)
    shifted = angles + pi
    mod = np.fmod(shifted, two_pi)
    mod = np.where(mod < 0, mod + two_pi, mod).astype(np.float32)
    expected = (-pi + mod).astype(np.float32)
    actual = wrap_angle(torch.from_numpy(angles)).numpy()
    np.testing.assert_array_equal(actual, expected)
    assert actual.min() >= -pi and actual.max() < pi


def test_norm_and_unit_vector():
    assert norm2d(torch.tensor([3.0, 4.0])).item() == 5.0
    unit = unit_vector(torch.tensor([0.0, math.pi / 2]))
    torch.testing.assert_close(unit, torch.tensor([[1.0, 0.0], [0.0, 1.0]]))

"""Planar geometry helpers with the reference's float32 semantics (spec sections 2.1 and 9)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

# float32 rounding of pi and 2*pi, as the reference's python-float constants become when
# combined with float32 tensors.
_PI = math.pi
_TWO_PI = 2.0 * math.pi


def wrap_angle(angle: Tensor) -> Tensor:
    """Wrap angles to [-pi, pi) with a floored mod, so an exact +pi maps to -pi. Any shape."""
    # torch.remainder is the floored mod (fmod, plus the divisor when the signs differ),
    # evaluated in the tensor's dtype; the float32 rounding of angle + pi decides which side
    # of the boundary near-antiparallel orientations land on, exactly as in the reference.
    return torch.remainder(angle + _PI, _TWO_PI) - _PI


def angle_between(ctr: Tensor, nbr: Tensor) -> Tensor:
    """Signed angle from ``ctr`` to ``nbr``, both [..., 2] -> [...].

    The dot product starts from +0 like a reduction sum: a zero ``nbr`` then gives +0 for
    the second atan2 argument and the angle is 0, where a plain ``cx*nx + cy*ny`` would give
    -0 (angle +pi) whenever both components of ``ctr`` are negative.
    """
    cx, cy = ctr[..., 0], ctr[..., 1]
    nx, ny = nbr[..., 0], nbr[..., 1]
    cross = cx * ny - cy * nx
    dot = (cx * nx + 0.0) + cy * ny
    return torch.atan2(cross, dot)


def norm2d(vec: Tensor) -> Tensor:
    """Euclidean norm of [..., 2] vectors -> [...]."""
    return torch.linalg.vector_norm(vec, dim=-1)


def unit_vector(angle: Tensor) -> Tensor:
    """(cos, sin) of angles [...] -> [..., 2]."""
    return torch.stack([angle.cos(), angle.sin()], dim=-1)

"""The evaluation's one exception type and the input checks every module shares."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from model.errors import InputError


class EvaluationError(InputError):
    """Inputs the evaluation cannot score: mismatched shapes, non-finite predictions, no ground
    truth (the test split), bad probabilities."""


def check_shape(name: str, array: NDArray, expected: tuple[int | None, ...]) -> None:
    """Raise unless ``array`` has ``len(expected)`` dims matching ``expected`` (None = any)."""
    shape = np.shape(array)
    ok = len(shape) == len(expected) and all(
        e is None or e == s for s, e in zip(shape, expected, strict=True))
    if not ok:
        want = "[" + ", ".join("*" if e is None else str(e) for e in expected) + "]"
        raise EvaluationError(f"{name} has shape {list(shape)}, expected {want}")


def check_finite(name: str, array: NDArray) -> None:
    """Raise if ``array`` holds NaN or inf, naming the first offending leading index."""
    bad = ~np.isfinite(array)
    if bad.any():
        first = np.argwhere(bad)[0]
        raise EvaluationError(f"{name} is not finite ({int(bad.sum())} values, first at index "
                              f"{tuple(int(i) for i in first)})")


def check_probabilities(name: str, prob: NDArray, atol: float | None = None) -> None:
    """Raise unless ``prob [..., K]`` is finite, non-negative and sums to more than 0 per row;
    with ``atol`` each row must also sum to 1 within ``atol`` (catches logits passed by mistake).
    """
    check_finite(name, prob)
    if (prob < 0).any():
        raise EvaluationError(f"{name} has negative probabilities")
    total = prob.sum(axis=-1)
    if (total <= 0).any():
        raise EvaluationError(f"{name} has a row of all-zero probabilities")
    if atol is not None and not np.allclose(total, 1.0, rtol=0.0, atol=atol):
        worst = float(np.abs(total - 1.0).max())
        raise EvaluationError(f"{name} rows must sum to 1 (worst is off by {worst:.3g})")

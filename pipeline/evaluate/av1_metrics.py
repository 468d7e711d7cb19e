"""Argoverse 1's forecasting metrics, vectorised over sequences.

Follows ``get_displacement_errors_and_miss_rate`` of argoverse-api
(``argoverse/evaluation/eval_forecasting.py``), checked against it on the fixture
``tests/fixtures/av1-metrics`` (made by ``tools/av1_metrics_reference.py``):

* Which guesses count: the first ``min(max_guesses, K)``. Without probabilities, in the
  given order; with them, after a stable sort by decreasing probability (so the most
  probable ones, ties kept in input order). Those probabilities are then renormalised to sum
  to 1 over the guesses that count.
* Only the first ``horizon`` steps are scored: ADE is the mean displacement over them, FDE
  the displacement at step ``horizon - 1``.
* "min" is the counted guess with the smallest FDE (the first on ties), and minADE is *its*
  ADE, not the smallest ADE. MR: minFDE > ``miss_threshold`` (strict).
* With probabilities, ``p`` is the renormalised probability of that guess:
  p-minADE / p-minFDE = minADE / minFDE + min(-log p, -log 0.05) (``p`` floored at 0.05),
  p-MR = 1 if missed else 1 - p, brier-minADE / brier-minFDE = minADE / minFDE + (1 - p)^2.

Unlike the reference, bad inputs raise :class:`EvaluationError` instead of being sliced
silently or failing later: a ``horizon`` outside ``1..H``, ``max_guesses < 1``, mismatched
shapes, non-finite values in the scored steps, negative or all-zero probabilities. Values are
computed in float64.
"""

from __future__ import annotations

import operator

import numpy as np
import torch
from av2.datasets.motion_forecasting.eval.metrics import (
    compute_ade,
    compute_brier_ade,
    compute_brier_fde,
    compute_fde,
    compute_is_missed_prediction,
)
from numpy.typing import NDArray

from pipeline.evaluate.errors import (
    EvaluationError,
    check_finite,
    check_probabilities,
    check_shape,
)
from pipeline.evaluate.metrics import MISS_THRESHOLD_M, kept_agents, summarise

#: The reference's metric names, in its order: without probabilities only the first three.
AV1_METRICS: tuple[str, ...] = ("minADE", "minFDE", "MR")
AV1_PROB_METRICS: tuple[str, ...] = AV1_METRICS + (
    "p-minADE", "p-minFDE", "p-MR", "brier-minADE", "brier-minFDE")
#: The reference's floor on the probability inside p-minADE / p-minFDE.
LOW_PROB_THRESHOLD = 0.05

SequenceMetrics = dict[str, NDArray[np.float64]]


def av1_sequence_metrics(trajectories: NDArray | torch.Tensor,
                         probabilities: NDArray | torch.Tensor | None,
                         gt: NDArray | torch.Tensor, max_guesses: int, horizon: int,
                         miss_threshold: float = MISS_THRESHOLD_M) -> SequenceMetrics:
    """Per-sequence AV1 metrics of ``trajectories [B, K, H, 2]`` against ``gt [B, H, 2]``.

    ``probabilities [B, K]`` (any non-negative scores with a positive sum per row) or None.
    Returns each of :data:`AV1_METRICS` (:data:`AV1_PROB_METRICS` with probabilities) as a
    float64 array ``[B]``, in input order; MR is 0/1 per sequence.
    """
    traj = _float64("trajectories", trajectories)
    check_shape("trajectories", traj, (None, None, None, 2))
    b, k, h, _ = traj.shape
    if b == 0 or k == 0:
        raise EvaluationError(f"trajectories have shape {list(traj.shape)}: no sequence or "
                              "no guess to score")
    truth = _float64("ground truth", gt)
    check_shape("ground truth", truth, (b, h, 2))
    max_guesses = _count("max_guesses", max_guesses)
    horizon = _count("horizon", horizon)
    if horizon > h:
        raise EvaluationError(f"horizon {horizon} is longer than the {h} steps given")
    traj, truth = traj[:, :, :horizon], truth[:, :horizon]
    check_finite("trajectories (first horizon steps)", traj)
    check_finite("ground truth (first horizon steps)", truth)

    n = min(max_guesses, k)
    rows = np.arange(b)
    if probabilities is None:
        counted = np.broadcast_to(np.arange(n), (b, n))
    else:
        prob = _float64("probabilities", probabilities)
        check_shape("probabilities", prob, (b, k))
        check_probabilities("probabilities", prob)
        counted = np.argsort(-prob, axis=1, kind="stable")[:, :n]
        prob = np.take_along_axis(prob, counted, axis=1)
        prob = prob / prob.sum(axis=1, keepdims=True)  # > 0: the top one is the row's largest

    # av2's helpers score [M, T, 2] against [M, T, 2]: the counted guesses' last steps are
    # stacked, each sequence's truth repeated per guess (FDE only reads the last step).
    guesses = traj[rows[:, None], counted]  # [B, n, T, 2]
    fde = compute_fde(guesses[:, :, -1:].reshape(b * n, 1, 2),
                      np.repeat(truth[:, -1:], n, axis=0)).reshape(b, n)
    best = fde.argmin(axis=1)  # first on ties, as the reference's strict "<"
    chosen = guesses[rows, best]  # [B, T, 2]
    out = {"minADE": compute_ade(chosen, truth), "minFDE": fde[rows, best]}
    missed = compute_is_missed_prediction(chosen, truth, miss_threshold)
    out["MR"] = missed.astype(np.float64)
    if probabilities is None:
        return out

    p = prob[rows, best]
    floor = -np.log(np.maximum(p, LOW_PROB_THRESHOLD))  # = min(-log p, -log 0.05)
    out["p-minADE"] = floor + out["minADE"]
    out["p-minFDE"] = floor + out["minFDE"]
    out["p-MR"] = np.where(missed, 1.0, 1.0 - p)
    out["brier-minADE"] = compute_brier_ade(chosen, truth, p)
    out["brier-minFDE"] = compute_brier_fde(chosen, truth, p)
    return out


def av1_metrics(trajectories: NDArray | torch.Tensor, probabilities: NDArray | torch.Tensor | None,
                gt: NDArray | torch.Tensor, max_guesses: int, horizon: int,
                miss_threshold: float = MISS_THRESHOLD_M) -> dict[str, float]:
    """The reference's output: the mean over sequences of :func:`av1_sequence_metrics`."""
    return summarise(av1_sequence_metrics(trajectories, probabilities, gt, max_guesses,
                                          horizon, miss_threshold))


def _float64(name: str, value: NDArray | torch.Tensor) -> NDArray[np.float64]:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise EvaluationError(f"{name} is not an array of numbers: {error}") from None


def _count(name: str, value: int) -> int:
    """A positive integer (no bool, no float)."""
    if isinstance(value, bool | np.bool_):
        raise EvaluationError(f"{name} must be a positive integer, got {value!r}")
    try:
        count = operator.index(value)
    except TypeError:
        raise EvaluationError(f"{name} must be a positive integer, got {value!r}") from None
    if count < 1:
        raise EvaluationError(f"{name} must be a positive integer, got {count}")
    return count


def av1_agent_metrics(traj: NDArray, prob: NDArray, gt: NDArray, gt_mask: NDArray | None = None,
                      miss_threshold: float = MISS_THRESHOLD_M) -> dict[str, NDArray]:
    """``pipeline.evaluate.metrics.agent_metrics``'s interface on AV1's metrics: each of its
    ``METRICS`` over the kept agents of ``traj [S, K, H, 2]``, ``prob [S, K]``, ``gt [S, H, 2]``.

    AV1 scores every one of the H steps, so a kept agent (one with a valid step) must have
    them all; agents without any are dropped, as the AV2 metrics do.
    """
    traj, gt = _float64("trajectories", traj), _float64("ground truth", gt)
    check_shape("trajectories", traj, (None, None, None, 2))
    s, k, h, _ = traj.shape
    mask = np.ones((s, h), dtype=bool) if gt_mask is None else np.asarray(gt_mask, dtype=bool)
    check_shape("ground-truth mask", mask, (s, h))
    kept = kept_agents(mask)
    partial = np.flatnonzero(kept & ~mask.all(axis=1))
    if partial.size:
        raise EvaluationError(f"{partial.size} agents lack ground truth at some of the {h} "
                              f"scored steps (first: row {partial[0]}); AV1 scores every step")
    traj, prob, gt = traj[kept], _float64("probabilities", prob)[kept], gt[kept]
    six = av1_sequence_metrics(traj, prob, gt, k, h, miss_threshold)
    one = av1_sequence_metrics(traj, prob, gt, 1, h, miss_threshold)
    return {"minADE6": six["minADE"], "minFDE6": six["minFDE"], "MR6": six["MR"],
            "brier_minFDE6": six["brier-minFDE"], "minADE1": one["minADE"],
            "minFDE1": one["minFDE"]}

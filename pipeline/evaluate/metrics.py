"""Per-agent metrics computed with av2's own functions.

Conventions (AV2's leaderboard and the reference, ``qcnet-spec.md`` section 6):

* Ground truth may miss steps (``gt_mask [S, H]``). Each agent is scored on its valid steps
  only; its final step is its last valid one. Agents with no valid step are dropped
  (:func:`kept_agents` says which), so every method is scored on the same agents.
* ``k*`` is the mode with the smallest final displacement (first on ties). minFDE6, MR6 and
  brier-minFDE6 are taken at ``k*``, and minADE6 is the ADE of ``k*``, not the smallest ADE
  over modes: AV2's minADE is that of the minFDE trajectory.
* MR6: minFDE6 > 2 m (av2's strict ``>``). brier-minFDE6 = minFDE6 + (1 - p[k*])^2, with the
  probabilities renormalised to sum to 1 first.
* minADE1 / minFDE1: ADE / FDE of the most probable mode (first on ties).

av2's functions reduce only over the step and coordinate axes, so they are called once per
chunk of agents sharing a mask pattern, with the modes of all those agents stacked along their
first axis and each agent's ground truth repeated per mode; a test checks this against
per-agent calls.
"""

from __future__ import annotations

import numpy as np
from av2.datasets.motion_forecasting.eval.metrics import (
    compute_ade,
    compute_brier_fde,
    compute_fde,
    compute_is_missed_prediction,
)
from numpy.typing import NDArray

from pipeline.evaluate.errors import EvaluationError, check_finite, check_probabilities

MISS_THRESHOLD_M = 2.0
#: Metric names, in report order. MR6 is per agent 0/1, so its mean is the miss rate.
METRICS: tuple[str, ...] = ("minADE6", "minFDE6", "MR6", "brier_minFDE6", "minADE1", "minFDE1")
_CHUNK = 4096

AgentMetrics = dict[str, NDArray[np.float64]]


def kept_agents(gt_mask: NDArray) -> NDArray[np.bool_]:
    """Agents with at least one valid ground-truth step: ``gt_mask [S, H] -> [S]``."""
    return np.asarray(gt_mask, dtype=bool).any(axis=1)


def agent_metrics(traj: NDArray, prob: NDArray, gt: NDArray, gt_mask: NDArray | None = None,
                  miss_threshold: float = MISS_THRESHOLD_M) -> AgentMetrics:
    """Score ``traj [S, K, H, 2]`` with probabilities ``prob [S, K]`` against ``gt [S, H, 2]``.

    ``gt_mask [S, H]`` marks valid steps (all valid when None); ``gt`` may hold anything,
    NaN included, at invalid steps. Returns each of :data:`METRICS` as an array over the kept
    agents (in input order).
    """
    traj = np.asarray(traj)
    if traj.ndim != 4 or traj.shape[-1] != 2:
        raise EvaluationError(f"predictions have shape {list(traj.shape)}, expected [S, K, H, 2]")
    s, k, h, _ = traj.shape
    prob = np.asarray(prob, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    mask = np.ones((s, h), dtype=bool) if gt_mask is None else np.asarray(gt_mask, dtype=bool)
    for name, array, shape in (("probabilities", prob, (s, k)), ("ground truth", gt, (s, h, 2)),
                               ("ground-truth mask", mask, (s, h))):
        if array.shape != shape:
            raise EvaluationError(f"{name} has shape {list(array.shape)}, expected "
                                  f"{list(shape)} to match predictions {list(traj.shape)}")
    check_finite("predicted trajectories", traj)
    check_probabilities("probabilities", prob)
    check_finite("ground truth at valid steps", np.where(mask[..., None], gt, 0.0))
    prob = prob / prob.sum(axis=1, keepdims=True)

    kept = kept_agents(mask)
    out = {name: np.empty(s) for name in METRICS}
    patterns, group = np.unique(mask[kept], axis=0, return_inverse=True)
    index = np.flatnonzero(kept)
    for g, valid in enumerate(patterns):
        members = index[group.reshape(-1) == g]
        for lo in range(0, len(members), _CHUNK):
            rows = members[lo:lo + _CHUNK]
            scores = _score(traj[rows][:, :, valid].astype(np.float64), prob[rows],
                            gt[rows][:, valid], miss_threshold)
            for name, value in scores.items():
                out[name][rows] = value
    return {name: value[kept] for name, value in out.items()}


def _score(traj: NDArray, prob: NDArray, gt: NDArray, miss_threshold: float) -> AgentMetrics:
    """av2's metrics for agents with fully valid ``traj [G, K, V, 2]``, ``gt [G, V, 2]``."""
    g, k = prob.shape
    modes = traj.reshape(g * k, *traj.shape[2:])
    truth = np.repeat(gt, k, axis=0)
    ade = compute_ade(modes, truth).reshape(g, k)
    fde = compute_fde(modes, truth).reshape(g, k)
    missed = compute_is_missed_prediction(modes, truth, miss_threshold).reshape(g, k)
    brier = compute_brier_fde(modes, truth, prob.reshape(-1)).reshape(g, k)
    rows = np.arange(g)
    best = fde.argmin(axis=1)
    top = prob.argmax(axis=1)
    return {"minADE6": ade[rows, best], "minFDE6": fde[rows, best],
            "MR6": missed[rows, best].astype(np.float64), "brier_minFDE6": brier[rows, best],
            "minADE1": ade[rows, top], "minFDE1": fde[rows, top]}


def summarise(metrics: AgentMetrics) -> dict[str, float]:
    """Dataset-level values: each metric's mean over agents."""
    return {name: float(np.mean(value)) for name, value in metrics.items()}

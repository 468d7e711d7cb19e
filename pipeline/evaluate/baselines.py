"""The trajectory-level baselines (the paper's Table I): the M frames' candidates aggregated into
N final modes by Top-K, NMS or K-means, as opposed to the learned aggregation of
``model/aggregation``.

Every function takes ``traj [..., M, K, H, 2]`` (the M frames' K candidates, already sliced to
the evaluation interval and expressed in one common frame) and ``logits [..., M, K]`` and
returns ``(traj [..., N, H, 2], prob [..., N])``. The leading ``...`` dims are a batch of
agents (none for one agent); N defaults to K. Outputs are sorted by probability, highest first,
and each agent's N probabilities sum to 1.

Candidate probabilities: each frame's logits go through their own softmax (a frame's K modes
compete only with each other, as the base was trained), and the M*K pooled candidates then get
those probabilities divided by M, so the pool sums to 1 and no frame outweighs another.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from pipeline.evaluate.errors import EvaluationError, check_finite

Aggregated = tuple[NDArray[np.float64], NDArray[np.float64]]

#: NMS suppression radius on endpoints (metres).
NMS_THRESHOLD_M = 2.5
#: Agents aggregated at once (bounds memory: float64 copies and [chunk, P, P] distances).
_CHUNK = 1024


def softmax(logits: NDArray) -> NDArray[np.float64]:
    """Softmax over the last axis, in float64."""
    z = np.asarray(logits, dtype=np.float64)
    z = np.exp(z - z.max(axis=-1, keepdims=True))
    return z / z.sum(axis=-1, keepdims=True)


def pooled_probabilities(logits: NDArray) -> NDArray[np.float64]:
    """Per-frame softmax then pooling: ``logits [..., M, K] -> prob [..., M*K]`` summing to 1."""
    p = softmax(logits) / np.shape(logits)[-2]
    return p.reshape(*p.shape[:-2], -1)


def _apply(traj: NDArray, logits: NDArray, num_modes: int | None,
           method: Callable[[NDArray, NDArray, int], Aggregated]) -> Aggregated:
    """Validate, then run ``method(x [s, P, H, 2], p [s, P], N)`` over chunks of agents.

    Within a chunk each agent's P = M*K pooled candidates are sorted by probability (highest
    first; stable, so ties go to the earlier frame, then the lower mode). Chunks bound memory:
    NMS and the K-means seeding build [s, P, P] distance matrices.
    """
    traj = np.asarray(traj)
    logits = np.asarray(logits)
    if traj.ndim < 4 or traj.shape[-1] != 2 or logits.shape != traj.shape[:-2]:
        raise EvaluationError(f"candidates [..., M, K, H, 2] {list(traj.shape)} and logits "
                              f"[..., M, K] {list(logits.shape)} do not match")
    batch = traj.shape[:-4]
    pool = traj.shape[-4] * traj.shape[-3]
    n = traj.shape[-3] if num_modes is None else num_modes
    if not 1 <= n <= pool:
        raise EvaluationError(f"cannot pick {n} modes from {pool} candidates")
    flat_traj = traj.reshape(-1, pool, *traj.shape[-2:])
    flat_logits = logits.reshape(-1, *logits.shape[-2:])
    out_traj = np.empty((flat_traj.shape[0], n, *traj.shape[-2:]))
    out_prob = np.empty((flat_traj.shape[0], n))
    for lo in range(0, flat_traj.shape[0], _CHUNK):
        x = flat_traj[lo:lo + _CHUNK].astype(np.float64)
        z = flat_logits[lo:lo + _CHUNK]
        check_finite(f"candidate trajectories (agents from {lo})", x)
        check_finite(f"candidate logits (agents from {lo})", z)
        p = pooled_probabilities(z)
        order = np.argsort(-p, axis=1, kind="stable")
        x = np.take_along_axis(x, order[:, :, None, None], axis=1)
        t, q = method(x, np.take_along_axis(p, order, axis=1), n)
        # Renormalise and sort the N modes by probability.
        q = q / q.sum(axis=1, keepdims=True)
        order = np.argsort(-q, axis=1, kind="stable")
        out_traj[lo:lo + _CHUNK] = np.take_along_axis(t, order[:, :, None, None], axis=1)
        out_prob[lo:lo + _CHUNK] = np.take_along_axis(q, order, axis=1)
    return out_traj.reshape(*batch, *out_traj.shape[1:]), out_prob.reshape(*batch, n)


def _top_k(x: NDArray, p: NDArray, n: int) -> Aggregated:
    return x[:, :n], p[:, :n]


def top_k(traj: NDArray, logits: NDArray, num_modes: int | None = None) -> Aggregated:
    """The N most probable of the pooled candidates."""
    return _apply(traj, logits, num_modes, _top_k)


def _nms(x: NDArray, p: NDArray, n: int, threshold: float) -> Aggregated:
    end = x[:, :, -1]
    close = np.linalg.norm(end[:, :, None] - end[:, None], axis=-1) < threshold  # [s, P, P]
    keep = np.zeros(p.shape, dtype=bool)
    # Greedy over ranks, vectorised over agents: rank r survives if no kept rank < r is close.
    for r in range(p.shape[1]):
        suppressed = (keep[:, :r] & close[:, r, :r]).any(axis=1)
        keep[:, r] = ~suppressed & (keep.sum(axis=1) < n)
    ranks = np.arange(p.shape[1])
    # Kept candidates first in rank order, then the suppressed ones in rank order.
    pick = np.argsort(np.where(keep, ranks, ranks + p.shape[1]), axis=1)[:, :n]
    return np.take_along_axis(x, pick[:, :, None, None], axis=1), np.take_along_axis(p, pick, 1)


def nms(traj: NDArray, logits: NDArray, num_modes: int | None = None,
        threshold: float = NMS_THRESHOLD_M) -> Aggregated:
    """Greedy endpoint NMS: walk the pool by probability and keep a candidate unless its
    endpoint is closer than ``threshold`` metres to an already kept one, until N are kept. If
    fewer than N survive, the most probable suppressed candidates fill the remaining slots."""
    return _apply(traj, logits, num_modes, lambda x, p, n: _nms(x, p, n, threshold))


def _greedy_init(points: NDArray, weight: NDArray, n: int) -> NDArray[np.float64]:
    """Deterministic k-means++ seeding, greedy over all candidates: start at the weighted
    medoid, then repeatedly add the point that lowers the weighted potential most.
    ``points [S, P, 2]``, ``weight [S, P]`` -> centres ``[S, n, 2]``."""
    d = ((points[:, :, None] - points[:, None]) ** 2).sum(-1)  # [S, P, P]
    rows = np.arange(points.shape[0])
    chosen = [np.argmin((weight[:, :, None] * d).sum(axis=1), axis=1)]
    nearest = d[rows, :, chosen[0]]  # [S, P] squared distance to the closest centre so far
    for _ in range(1, n):
        potential = (weight[:, :, None] * np.minimum(nearest[:, :, None], d)).sum(axis=1)
        chosen.append(np.argmin(potential, axis=1))
        nearest = np.minimum(nearest, d[rows, :, chosen[-1]])
    return points[rows[:, None], np.stack(chosen, axis=1)]


def _lloyd(points: NDArray, weight: NDArray, centres: NDArray, max_iter: int
           ) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """Weighted Lloyd iterations until no agent's assignment changes (or ``max_iter``).
    Returns the final assignment ``[S, P]`` and centres ``[S, n, 2]`` (``max_iter`` >= 1)."""
    n = centres.shape[1]
    assign = None
    for _ in range(max_iter):
        new = ((points[:, :, None] - centres[:, None]) ** 2).sum(-1).argmin(axis=2)
        if assign is not None and np.array_equal(new, assign):
            break
        assign = new
        member = (assign[:, :, None] == np.arange(n)) * weight[:, :, None]  # [S, P, n]
        mass = member.sum(axis=1)
        moved = (member.transpose(0, 2, 1) @ points) / np.maximum(mass, 1e-300)[..., None]
        # An emptied (or zero-weight) cluster keeps its centre rather than collapsing to 0.
        centres = np.where(mass[..., None] > 0, moved, centres)
    return assign, centres


def _kmeans(x: NDArray, p: NDArray, n: int, weighted: bool, max_iter: int) -> Aggregated:
    end = x[:, :, -1]
    w = p if weighted else np.ones_like(p)
    assign, centres = _lloyd(end, w, _greedy_init(end, w, n), max_iter)
    member = assign[:, :, None] == np.arange(n)  # [s, P, n]
    # Member weights for the cluster trajectory; a weighted cluster whose probabilities
    # underflowed to 0 falls back to the plain member mean.
    mw = member * w[:, :, None]
    mw = np.where((mw.sum(axis=1) > 0)[:, None], mw, member)
    total = (mw.transpose(0, 2, 1) @ x.reshape(*x.shape[:2], -1)).reshape(len(x), n, *x.shape[2:])
    mean = total / np.maximum(mw.sum(axis=1), 1e-300)[..., None, None]
    # Only duplicate endpoints can leave a cluster empty: it takes the candidate nearest its
    # centre, with probability 0.
    near = ((end[:, :, None] - centres[:, None]) ** 2).sum(-1).argmin(axis=1)  # [s, n]
    fallback = np.take_along_axis(x, near[:, :, None, None], axis=1)
    traj = np.where((member.sum(axis=1) > 0)[..., None, None], mean, fallback)
    return traj, (member * p[:, :, None]).sum(axis=1)


def kmeans(traj: NDArray, logits: NDArray, num_modes: int | None = None,
           max_iter: int = 100) -> Aggregated:
    """K-means on candidate endpoints into N clusters: a cluster's trajectory is its members'
    mean, its probability their summed probability."""
    return _apply(traj, logits, num_modes, lambda x, p, n: _kmeans(x, p, n, False, max_iter))


def weighted_kmeans(traj: NDArray, logits: NDArray, num_modes: int | None = None,
                    max_iter: int = 100) -> Aggregated:
    """Probability-weighted K-means: seeding, centroids and the member mean giving each
    cluster's trajectory are all weighted by the candidates' probabilities."""
    return _apply(traj, logits, num_modes, lambda x, p, n: _kmeans(x, p, n, True, max_iter))


#: The trajectory-level methods, by the row names the report uses.
BASELINES: dict[str, Callable[[NDArray, NDArray], Aggregated]] = {
    "top_k": top_k,
    "nms": nms,
    "kmeans": kmeans,
    "weighted_kmeans": weighted_kmeans,
}

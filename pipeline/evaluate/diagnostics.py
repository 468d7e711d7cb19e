"""What bounds the gain of any aggregation, so that a null result explains itself.

Every function takes the cached frame predictions ``candidates [S, M, K, H, 2]`` (oldest frame
first, sliced to the evaluation interval, in the latest frame's agent frame), their
``logits [S, M, K]``, and the ground truth ``gt [S, H, 2]`` with ``gt_mask [S, H]``; agents
with no valid step are dropped, as in :mod:`pipeline.evaluate.metrics`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray
from torch import nn

from model.variant import Variant
from pipeline.evaluate.aggregation import softmax
from pipeline.evaluate.metrics import agent_metrics, kept_agents, summarise

_CHUNK = 2048


def _chunked(s: int):
    return (slice(lo, lo + _CHUNK) for lo in range(0, s, _CHUNK))


def oracle(candidates: NDArray, gt: NDArray, gt_mask: NDArray) -> dict[str, float]:
    """The best of all M*K frame candidates (minADE/minFDE/MR over the union): no aggregation
    that picks among the candidates can do better."""
    s, m, k = candidates.shape[:3]
    parts = []
    for sl in _chunked(s):
        pool = candidates[sl].reshape(-1, m * k, *candidates.shape[-2:])
        uniform = np.full(pool.shape[:2], 1.0 / (m * k))
        parts.append(agent_metrics(pool, uniform, gt[sl], gt_mask[sl]))
    means = summarise({key: np.concatenate([p[key] for p in parts]) for key in parts[0]})
    n = m * k
    return {f"minADE{n}": means["minADE6"], f"minFDE{n}": means["minFDE6"],
            f"MR{n}": means["MR6"], "pool": n}


def per_frame(variant: Variant, candidates: NDArray, logits: NDArray, gt: NDArray,
              gt_mask: NDArray) -> list[dict[str, Any]]:
    """Each frame's own K modes scored alone on the same evaluated steps, oldest first."""
    rows = []
    m = candidates.shape[1]
    for frame, step in enumerate(variant.frame_steps):
        parts = [agent_metrics(candidates[sl, frame], softmax(logits[sl, frame]), gt[sl],
                               gt_mask[sl]) for sl in _chunked(len(candidates))]
        means = summarise({key: np.concatenate([p[key] for p in parts]) for key in parts[0]})
        rows.append({"frame": f"t-{m - 1 - frame}" if frame < m - 1 else "t", "step": step,
                     **{key: means[key] for key in ("minADE6", "minFDE6", "MR6")}})
    return rows


def diversity(candidates: NDArray, kept: NDArray) -> list[float]:
    """Per frame (oldest first): mean over agents and modes of the distance from a mode's
    endpoint to the nearest endpoint of the latest frame's modes (0 for the latest frame)."""
    end = np.asarray(candidates[kept][..., -1, :], dtype=np.float64)  # [S, M, K, 2]
    latest = end[:, -1]  # [S, K, 2]
    gap = np.linalg.norm(end[:, :, :, None] - latest[:, None, None], axis=-1).min(-1)
    return [float(v) for v in gap.mean(axis=(0, 2))]


def constant_velocity(variant: Variant, last: NDArray, previous: NDArray, heading: NDArray,
                      valid: NDArray, gt: NDArray, gt_mask: NDArray) -> dict[str, float]:
    """One constant-velocity mode from the last two observed positions (city frame,
    ``last``/``previous [S, 2]``, ``valid [S]`` where both exist, else standing still),
    rotated into each agent's frame, on the same evaluated steps."""
    step = np.where(valid[:, None], np.asarray(last, np.float64) - previous, 0.0)  # [S, 2]
    c, s = np.cos(-np.asarray(heading, np.float64)), np.sin(-np.asarray(heading, np.float64))
    local = np.stack([c * step[:, 0] - s * step[:, 1], s * step[:, 0] + c * step[:, 1]], -1)
    ahead = np.arange(variant.num_future_steps)[variant.horizon_slice(variant.latest_step)] + 1
    traj = local[:, None, None, :] * ahead[None, None, :, None]  # [S, 1, H, 2]
    means = summarise(agent_metrics(traj, np.ones((len(traj), 1)), gt, gt_mask))
    return {key: means[key] for key in ("minADE6", "minFDE6", "MR6")}


def gains(decoder: nn.Module) -> dict[str, float] | None:
    """RMS of the zero-initialised post-norm gains of a ``cross_attn`` decoder's aggregation
    layer (weights and biases of the attention and feed-forward branches); None otherwise."""
    layer = getattr(decoder, "agg_attn_layer", None)
    if layer is None:
        return None
    out = {}
    for branch in ("attn_postnorm", "ff_postnorm"):
        norm = getattr(layer, branch)
        for part in ("weight", "bias"):
            value = getattr(norm, part).detach().double()
            out[f"{branch}.{part}"] = float(value.pow(2).mean().sqrt())
    return out


def diagnose(variant: Variant, arrays: dict[str, NDArray],
             decoders: dict[str, nn.Module]) -> dict[str, Any]:
    """All of the above from eval-val's arrays (``traj``, ``pi``, ``gt``, ``gt_mask``,
    ``origin``, ``previous``, ``previous_valid``, ``heading``) and its decoders by row name."""
    gt, mask = arrays["gt"], np.asarray(arrays["gt_mask"], dtype=bool)
    kept = kept_agents(mask)
    baseline = [agent_metrics(arrays["traj"][sl, -1], softmax(arrays["pi"][sl, -1]), gt[sl],
                              mask[sl]) for sl in _chunked(len(gt))]
    base = summarise({key: np.concatenate([p[key] for p in baseline]) for key in baseline[0]})
    return {
        "latest_frame": {key: base[key] for key in ("minADE6", "minFDE6", "MR6")},
        "oracle": oracle(arrays["traj"], gt, mask),
        "per_frame": per_frame(variant, arrays["traj"], arrays["pi"], gt, mask),
        "diversity_m": diversity(arrays["traj"], kept),
        "constant_velocity": constant_velocity(
            variant, arrays["origin"], arrays["previous"], arrays["heading"],
            arrays["previous_valid"], gt, mask),
        "gains": {name: g for name, d in decoders.items() if (g := gains(d)) is not None},
    }

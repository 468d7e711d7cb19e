"""What bounds the gain of any aggregation, so that a null result explains itself.

Every function takes the cached frame predictions ``candidates [S, M, K, H, 2]`` (oldest frame
first, sliced to the evaluation interval, in the latest frame's agent frame), their
``logits [S, M, K]``, and the ground truth ``gt [S, H, 2]`` with ``gt_mask [S, H]``; agents
with no valid step are dropped, as in :mod:`pipeline.evaluate.metrics`. ``frame_mask
[S, M]`` marks the frames at which the base predicted the agent (the cache stores zeros at
the others, which must not count as candidates); the latest frame is always there.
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


def oracle(candidates: NDArray, gt: NDArray, gt_mask: NDArray,
           frame_mask: NDArray | None = None) -> dict[str, float]:
    """The best of all M*K frame candidates (minADE/minFDE/MR over the union): no aggregation
    that picks among the candidates can do better. Missing frames count as copies of the
    latest frame's candidates, which leaves the minimum unchanged."""
    s, m, k = candidates.shape[:3]
    if frame_mask is not None:
        candidates = np.where(np.asarray(frame_mask, bool)[:, :, None, None, None], candidates,
                              candidates[:, -1:])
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
              gt_mask: NDArray, frame_mask: NDArray | None = None) -> list[dict[str, Any]]:
    """Each frame's own K modes scored alone on the same evaluated steps, oldest first, over
    the agents the base predicted at that frame (``agents``; NaN metrics when none)."""
    rows = []
    s, m = candidates.shape[:2]
    present = np.ones((s, m), bool) if frame_mask is None else np.asarray(frame_mask, bool)
    for frame, step in enumerate(variant.frame_steps):
        idx = np.flatnonzero(present[:, frame] & kept_agents(gt_mask))
        parts = [agent_metrics(candidates[i, frame], softmax(logits[i, frame]), gt[i],
                               gt_mask[i]) for i in np.array_split(idx, max(1, len(idx) // _CHUNK))
                 if len(i)]
        means = (summarise({key: np.concatenate([p[key] for p in parts]) for key in parts[0]})
                 if parts else dict.fromkeys(("minADE6", "minFDE6", "MR6"), float("nan")))
        rows.append({"frame": f"t-{m - 1 - frame}" if frame < m - 1 else "t", "step": step,
                     "agents": int(len(idx)),
                     **{key: means[key] for key in ("minADE6", "minFDE6", "MR6")}})
    return rows


def diversity(candidates: NDArray, kept: NDArray, frame_mask: NDArray | None = None
              ) -> list[float]:
    """Per frame (oldest first): mean over the agents predicted at that frame and their modes
    of the distance from a mode's endpoint to the nearest endpoint of the latest frame's modes
    (0 for the latest frame; NaN for a frame without agents)."""
    end = np.asarray(candidates[kept][..., -1, :], dtype=np.float64)  # [S, M, K, 2]
    present = (np.ones(end.shape[:2], bool) if frame_mask is None
               else np.asarray(frame_mask, bool)[kept])
    latest = end[:, -1]  # [S, K, 2]
    gap = np.linalg.norm(end[:, :, :, None] - latest[:, None, None], axis=-1).min(-1).mean(-1)
    count = present.sum(axis=0)
    total = np.where(present, gap, 0.0).sum(axis=0)
    return [float(t / c) if c else float("nan") for t, c in zip(total, count, strict=True)]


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
    ``frame_mask``, ``origin``, ``previous``, ``previous_valid``, ``heading``) and its decoders
    by row name."""
    gt, mask = arrays["gt"], np.asarray(arrays["gt_mask"], dtype=bool)
    frames = arrays.get("frame_mask")
    kept = kept_agents(mask)
    baseline = [agent_metrics(arrays["traj"][sl, -1], softmax(arrays["pi"][sl, -1]), gt[sl],
                              mask[sl]) for sl in _chunked(len(gt))]
    base = summarise({key: np.concatenate([p[key] for p in baseline]) for key in baseline[0]})
    return {
        "latest_frame": {key: base[key] for key in ("minADE6", "minFDE6", "MR6")},
        "oracle": oracle(arrays["traj"], gt, mask, frames),
        "per_frame": per_frame(variant, arrays["traj"], arrays["pi"], gt, mask, frames),
        "diversity_m": diversity(arrays["traj"], kept, frames),
        "constant_velocity": constant_velocity(
            variant, arrays["origin"], arrays["previous"], arrays["heading"],
            arrays["previous_valid"], gt, mask),
        "gains": {name: g for name, d in decoders.items() if (g := gains(d)) is not None},
    }

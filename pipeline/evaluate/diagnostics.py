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
import torch
from numpy.typing import NDArray
from torch import nn

from model.metrics import collapse_flag, displacement_metrics, mode_coverage, win_shares
from model.metrics import constant_velocity as cv_extrapolation
from model.variant import Variant
from pipeline.evaluate.baselines import softmax
from pipeline.evaluate.metrics import agent_metrics, kept_agents, summarise
from pipeline.evaluate.submission import agent_to_world

#: What the diagnostics report of a set of modes (minADE/minFDE/MR of its best mode).
SCORES = ("minADE6", "minFDE6", "MR6")


def _means(traj: NDArray, prob: NDArray, gt: NDArray, gt_mask: NDArray) -> dict[str, float]:
    """:data:`SCORES` of ``traj [S, K, H, 2]`` averaged over the kept agents (agent_metrics
    bounds its own memory)."""
    means = summarise(agent_metrics(traj, prob, gt, gt_mask))
    return {key: means[key] for key in SCORES}


def oracle(candidates: NDArray, gt: NDArray, gt_mask: NDArray,
           frame_mask: NDArray | None = None) -> dict[str, float]:
    """The best of all M*K frame candidates (minADE/minFDE/MR over the union): no aggregation
    that picks among the candidates can do better. Missing frames count as copies of the
    latest frame's candidates, which leaves the minimum unchanged."""
    s, m, k = candidates.shape[:3]
    if frame_mask is not None:
        candidates = np.where(np.asarray(frame_mask, bool)[:, :, None, None, None], candidates,
                              candidates[:, -1:])
    n = m * k
    pool = candidates.reshape(s, n, *candidates.shape[-2:])
    means = _means(pool, np.full((s, n), 1.0 / n), gt, gt_mask)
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
        means = (_means(candidates[idx, frame], softmax(logits[idx, frame]), gt[idx],
                        gt_mask[idx]) if len(idx) else dict.fromkeys(SCORES, float("nan")))
        rows.append({"frame": f"t-{m - 1 - frame}" if frame < m - 1 else "t", "step": step,
                     "agents": int(len(idx)), **means})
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
    traj = cv_extrapolation(torch.from_numpy(step), torch.as_tensor(heading, dtype=torch.float64),
                            variant.num_future_steps, dt=1.0).numpy()  # [S, F, 2], per step
    traj = traj[:, None, variant.horizon_slice(variant.latest_step)]  # [S, 1, H, 2]
    return _means(traj, np.ones((len(traj), 1)), gt, gt_mask)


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


def base_coverage(candidates: NDArray, logits: NDArray, gt: NDArray, gt_mask: NDArray
                  ) -> dict[str, Any]:
    """How the base's latest-frame modes cover the futures (``model.metrics``: minFDE6 and
    minFDE1, the mean distance between mode endpoints, each mode's share of the wins, the
    collapse rule), on the evaluated steps of the kept agents."""
    keep = kept_agents(gt_mask)
    loc = torch.from_numpy(np.asarray(candidates[keep, -1], np.float64))
    target = torch.from_numpy(np.asarray(gt[keep], np.float64))
    mask = torch.from_numpy(np.asarray(gt_mask[keep], bool))
    pi = torch.from_numpy(np.asarray(logits[keep, -1], np.float64))
    coverage = mode_coverage(loc, pi, target, mask)
    min_fde = float(displacement_metrics(loc, pi, target, mask)["minFDE"].mean())
    min_fde1 = float(coverage["minFDE1"].mean())
    shares = win_shares(coverage["winner"], loc.shape[1])
    return {"minFDE6": min_fde, "minFDE1": min_fde1,
            "spread_m": float(coverage["spread"].mean()), "win_shares": shares.tolist(),
            **collapse_flag(min_fde, min_fde1, shares)}


def missing_behaviours(candidates: NDArray, logits: NDArray, gt: NDArray, gt_mask: NDArray,
                       learned: dict[str, tuple[NDArray, NDArray]],
                       frame_mask: NDArray | None = None) -> dict[str, Any]:
    """The paper's mechanism measured directly: how often the base's 6 modes cover the
    future at the previous frame (t-1) but miss it at the latest (t), and the share of those
    misses each learned row (``learned[name] = (traj [S, K, H, 2], logits [S, K])``)
    recovers (hits at t). Over the kept agents the base predicted at both frames; a hit is
    MR6 = 0 on the evaluated steps."""
    keep = kept_agents(gt_mask)
    if frame_mask is not None:
        keep &= np.asarray(frame_mask, bool)[:, -2]
    idx = np.flatnonzero(keep)

    def missed(traj: NDArray, pi: NDArray) -> NDArray:
        return agent_metrics(traj[idx], softmax(pi[idx]), gt[idx], gt_mask[idx])["MR6"] > 0

    before = missed(candidates[:, -2], logits[:, -2])
    now = missed(candidates[:, -1], logits[:, -1])
    lost = ~before & now
    out: dict[str, Any] = {"agents": int(idx.size), "hit_then_missed": int(lost.sum()),
                           "rate": float(lost.mean()) if idx.size else float("nan"),
                           "recovered": {}}
    for name, (traj, pi) in learned.items():
        hits = ~missed(traj, pi)
        out["recovered"][name] = (float((lost & hits).sum() / lost.sum()) if lost.any()
                                  else float("nan"))
    return out


def consistency(candidates: NDArray, logits: NDArray, gt_mask: NDArray,
                frame_mask: NDArray | None = None) -> float:
    """The mean displacement (m) between the base's most likely trajectory at the previous
    frame and at the latest one, over their common (evaluated) steps, of the kept agents the
    base predicted at both."""
    keep = kept_agents(gt_mask)
    if frame_mask is not None:
        keep &= np.asarray(frame_mask, bool)[:, -2]
    rows = np.flatnonzero(keep)
    if not rows.size:
        return float("nan")
    top = [candidates[rows, f, logits[rows, f].argmax(-1)] for f in (-2, -1)]  # [S, H, 2]
    return float(np.linalg.norm(top[0] - top[1], axis=-1).mean())


def consistency_across(now: tuple[NDArray, NDArray], before: tuple[NDArray, NDArray],
                       frames: tuple[tuple[NDArray, NDArray], tuple[NDArray, NDArray]],
                       keep: NDArray) -> float:
    """The mean displacement (m) between a method's most likely trajectory at the previous
    frame and at the latest one, for predictions from two caches (``cache-queries --variant
    <v>-lag1`` and the standard one).

    ``now`` and ``before`` are (``traj [S, K, H, 2]``, ``pi [S, K]``) over the same H scenario
    steps, each in its own cache's agent frames; ``frames`` gives each one's (origin [S, 2],
    heading [S]) to put them in the world; ``keep [S]`` the agents counted.
    """
    rows = np.flatnonzero(keep)
    if not rows.size:
        return float("nan")
    tops = []
    for (traj, pi), (origin, heading) in zip((before, now), frames, strict=True):
        top = traj[rows, pi[rows].argmax(-1)]  # [S, H, 2]
        tops.append(agent_to_world(top, origin[rows], heading[rows]))
    return float(np.linalg.norm(tops[0] - tops[1], axis=-1).mean())


def diagnose(variant: Variant, arrays: dict[str, NDArray],
             decoders: dict[str, nn.Module]) -> dict[str, Any]:
    """All of the above from eval-val's arrays (``traj``, ``pi``, ``gt``, ``gt_mask``,
    ``frame_mask``, ``origin``, ``previous``, ``previous_valid``, ``heading``) and its decoders
    by row name."""
    gt, mask = arrays["gt"], np.asarray(arrays["gt_mask"], dtype=bool)
    frames = arrays.get("frame_mask")
    each = per_frame(variant, arrays["traj"], arrays["pi"], gt, mask, frames)
    return {
        # The latest frame holds every kept agent: its row is the single-frame baseline.
        "latest_frame": {key: each[-1][key] for key in SCORES},
        "base_coverage": base_coverage(arrays["traj"], arrays["pi"], gt, mask),
        "oracle": oracle(arrays["traj"], gt, mask, frames),
        "per_frame": each,
        "diversity_m": diversity(arrays["traj"], kept_agents(mask), frames),
        "constant_velocity": constant_velocity(
            variant, arrays["origin"], arrays["previous"], arrays["heading"],
            arrays["previous_valid"], gt, mask),
        "gains": {name: g for name, d in decoders.items() if (g := gains(d)) is not None},
        "missing_behaviours": missing_behaviours(
            arrays["traj"], arrays["pi"], gt, mask,
            {name: (arrays[f"{name}/traj"], arrays[f"{name}/pi"]) for name in decoders},
            frames),
        "consistency_m": {"single_frame": consistency(arrays["traj"], arrays["pi"], mask,
                                                      frames)},
    }

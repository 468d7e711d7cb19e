"""Validation metrics of the base training loop (the reference's definitions, spec section 6).

The evaluation stage reports with av2's own metric functions; these are the cheap, batched
torch versions used while training, and they agree with av2 on fully observed futures.
"""

from __future__ import annotations

import torch
from torch import Tensor

MISS_THRESHOLD_M = 2.0


def to_agent_frame(position: Tensor, origin: Tensor, heading: Tensor) -> Tensor:
    """World positions [A, S, 2] -> each agent's frame given origin [A, 2] and heading [A]."""
    cos, sin = torch.cos(heading)[:, None], torch.sin(heading)[:, None]
    d = position - origin[:, None]
    return torch.stack([d[..., 0] * cos + d[..., 1] * sin, -d[..., 0] * sin + d[..., 1] * cos], -1)


def displacement_metrics(loc: Tensor, pi: Tensor, target: Tensor, mask: Tensor
                         ) -> dict[str, Tensor]:
    """Per-agent minADE, minFDE, miss, brier-minFDE over K modes.

    loc [A, K, S, 2], pi [A, K] logits, target [A, S, 2], mask [A, S] bool. Agents without a
    valid step must be filtered out beforehand. The final step is each agent's last valid one;
    minADE is the ADE of the minFDE mode (the reference's choice).
    """
    steps = torch.arange(mask.shape[1], device=mask.device)
    last = torch.where(mask, steps, -1).amax(dim=1)  # [A]
    rows = torch.arange(loc.shape[0], device=loc.device)
    err = torch.linalg.vector_norm(loc - target[:, None], dim=-1)  # [A, K, S]
    fde = err[rows, :, last]  # [A, K]
    min_fde, best = fde.min(dim=1)
    ade = (err[rows, best] * mask).sum(-1) / mask.sum(-1)
    prob = torch.softmax(pi, dim=-1)[rows, best]
    return {"minADE": ade, "minFDE": min_fde, "MR": (min_fde > MISS_THRESHOLD_M).float(),
            "brier_minFDE": min_fde + (1.0 - prob) ** 2}


def constant_velocity(velocity: Tensor, heading: Tensor, num_steps: int, dt: float) -> Tensor:
    """Constant-velocity extrapolation in each agent's frame: [A, num_steps, 2].

    velocity [A, 2] world frame at the current step, heading [A] the frame's heading.
    """
    zero = torch.zeros_like(velocity)
    v = to_agent_frame((velocity * dt)[:, None], zero, heading)[:, 0]  # per-step displacement
    return v[:, None] * torch.arange(1, num_steps + 1, dtype=v.dtype, device=v.device)[:, None]


def mode_coverage(loc: Tensor, pi: Tensor, target: Tensor, mask: Tensor) -> dict[str, Tensor]:
    """Per agent, how much the K modes cover: the diagnostics of a collapsed decoder.

    loc [A, K, S, 2], pi [A, K] logits, target [A, S, 2], mask [A, S] bool (as for
    ``displacement_metrics``). Returns, each [A]: ``minFDE1`` (the FDE of the most likely
    mode), ``spread`` (the mean distance between the K mode endpoints over the K(K-1)/2
    pairs, at the agent's last valid step) and ``winner`` (the index of the minFDE mode,
    from which ``win_shares`` counts each mode's share of the winner-takes-all wins).
    """
    steps = torch.arange(mask.shape[1], device=mask.device)
    last = torch.where(mask, steps, -1).amax(dim=1)
    rows = torch.arange(loc.shape[0], device=loc.device)
    ends = loc[rows, :, last]  # [A, K, 2]
    fde = torch.linalg.vector_norm(ends - target[rows, last][:, None], dim=-1)  # [A, K]
    num_modes = loc.shape[1]
    pair = torch.cdist(ends, ends).sum(dim=(1, 2)) / max(num_modes * (num_modes - 1), 1)
    return {"minFDE1": fde[rows, pi.argmax(dim=-1)], "spread": pair,
            "winner": fde.argmin(dim=-1)}


def win_shares(winner: Tensor, num_modes: int) -> Tensor:
    """[K] each mode's share of the agents it wins (``mode_coverage``'s ``winner`` [A])."""
    counts = torch.bincount(winner, minlength=num_modes).to(torch.float64)
    return counts / counts.sum().clamp(min=1)


#: A base is flagged as collapsed when its 6 modes add less than half over its top mode
#: (minFDE6 above half of minFDE1) or when fewer than half of its modes win in effect (the
#: exponential of the win shares' entropy, the "effective number" of modes, below K/2). A
#: converged QCNet on AV2 sits near 0.3 on the first (minFDE6 1.25 m against minFDE1 4.3 m
#: in the reference's published figures), and spreads its wins over every mode.
COLLAPSE_MAX_FDE_RATIO = 0.5
COLLAPSE_MIN_EFFECTIVE_MODES_SHARE = 0.5


def effective_modes(shares: Tensor) -> float:
    """exp(entropy) of the win shares: K when every mode wins equally often, 1 when one does."""
    p = shares[shares > 0]
    return float(torch.exp(-(p * p.log()).sum()))


def collapse_flag(min_fde6: float, min_fde1: float, shares: Tensor) -> dict[str, float | bool]:
    """The collapse rule over a base's means (``COLLAPSE_*``), with the figures it reads."""
    ratio = min_fde6 / max(min_fde1, 1e-9)
    effective = effective_modes(shares)
    collapsed = (ratio > COLLAPSE_MAX_FDE_RATIO
                 or effective < COLLAPSE_MIN_EFFECTIVE_MODES_SHARE * shares.numel())
    return {"fde6_over_fde1": ratio, "effective_modes": effective, "collapsed": collapsed}

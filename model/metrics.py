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

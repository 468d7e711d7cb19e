"""The reference training loss (spec section 6), vectorised over agents and modes."""

from __future__ import annotations

import torch
from torch import Tensor

from model.qcnet.config import QCNetConfig

# Scales are >= 0.1 by construction; the clamp only guards the log in value.
_MIN_SCALE = 1e-6


def agent_frame_targets(batch: dict, num_historical_steps: int) -> Tensor:
    """Future positions in each agent's frame at step T-1 -> [A, F, 2] (F = steps after T)."""
    steps = num_historical_steps
    pos = batch["agent__position"][..., :2]
    origin = pos[:, steps - 1]
    head = batch["agent__heading"][:, steps - 1]
    cos, sin = head.cos().unsqueeze(1), head.sin().unsqueeze(1)
    delta = pos[:, steps:] - origin.unsqueeze(1)
    dx, dy = delta[..., 0], delta[..., 1]
    return torch.stack([dx * cos + dy * sin, -dx * sin + dy * cos], dim=-1)


def laplace_nll(loc: Tensor, scale: Tensor, target: Tensor) -> Tensor:
    """Per-coordinate Laplace NLL ``log(2b) + |y - mu| / b`` (b clamped in value only)."""
    scale = scale + (scale.clamp(min=_MIN_SCALE) - scale).detach()
    return torch.log(2 * scale) + (target - loc).abs() / scale


def qcnet_loss(
    outputs: dict[str, Tensor], batch: dict, config: QCNetConfig
) -> dict[str, Tensor]:
    """Reference loss: ``total = reg_propose + reg_refine + cls``, all scalars.

    The mixture term scores the endpoint, the last future step. A streaming window whose
    current step is past T-1 predicts steps the scenario does not have, so its last step is
    never observed and the reference's term would be zero on it: given ``agent__steps_left``
    (the steps each agent's scenario has after its window's current step), the endpoint is
    the last step the scenario has (the same as the reference's on the standard window).

    Args:
        outputs: the model's loc_/scale_ propose and refine [A, K, F, 2] and pi [A, K].
        batch: a collated batch (positions, headings and predict_mask of T + F steps;
            optionally ``agent__steps_left`` [A]).
        config: gives T, the number of history steps.
    """
    steps = config.num_historical_steps
    target = agent_frame_targets(batch, steps)  # [A, F, 2]
    reg_mask = batch["agent__predict_mask"][:, steps:]  # [A, F]
    loc_p, scale_p = outputs["loc_propose"], outputs["scale_propose"]
    loc_r, scale_r = outputs["loc_refine"], outputs["scale_refine"]
    num_agents, num_future = reg_mask.shape
    rows = torch.arange(num_agents, device=loc_p.device)
    endpoint = torch.full((num_agents,), num_future - 1, device=loc_p.device)
    if "agent__steps_left" in batch:
        steps_left = batch["agent__steps_left"].to(loc_p.device)
        endpoint = (steps_left - 1).clamp(0, num_future - 1)  # future index of the last one
    cls_mask = reg_mask[rows, endpoint]  # [A]
    maskf = reg_mask.to(loc_p.dtype)

    # Winner on the proposal, summed (not averaged) over valid steps; argmin takes the first.
    dist = torch.linalg.vector_norm(loc_p.detach() - target.unsqueeze(1), dim=-1)  # [A, K, F]
    best_mode = (dist * maskf.unsqueeze(1)).sum(dim=-1).argmin(dim=-1)

    def regression(loc: Tensor, scale: Tensor) -> Tensor:
        nll = laplace_nll(loc[rows, best_mode], scale[rows, best_mode], target).sum(-1)
        per_step = (nll * maskf).sum(dim=0) / maskf.sum(dim=0).clamp(min=1)  # [F]
        return per_step.mean()

    reg_propose = regression(loc_p, scale_p)
    reg_refine = regression(loc_r, scale_r)

    # Mixture NLL at the endpoint on detached refined parameters: gradients reach pi only.
    last_nll = laplace_nll(
        loc_r[rows, :, endpoint].detach(), scale_r[rows, :, endpoint].detach(),
        target[rows, endpoint].unsqueeze(1)
    ).sum(-1)  # [A, K]
    last_nll = last_nll * cls_mask.to(last_nll.dtype).unsqueeze(1)
    log_pi = torch.log_softmax(outputs["pi"], dim=-1)
    mixture = -torch.logsumexp(log_pi - last_nll, dim=-1)  # [A]
    clsf = cls_mask.to(mixture.dtype)
    cls = (mixture * clsf).sum() / clsf.sum().clamp(min=1)
    return {
        "total": reg_propose + reg_refine + cls,
        "reg_propose": reg_propose,
        "reg_refine": reg_refine,
        "cls": cls,
    }


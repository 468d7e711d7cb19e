"""The base's training loss on cached ground truth.

``model.qcnet.losses.qcnet_loss`` reads its targets from a collated shard batch. The cache already
holds them in each target's frame at the latest step, so we hand ``qcnet_loss`` the batch of
agents that sit at that frame's origin facing +x: its frame change is then the identity, and
the formulas (winner on the proposal, Laplace NLL of proposal and refinement, mixture NLL on
the detached refined last step, the step mask) stay the base's, written once.
"""

from __future__ import annotations

from functools import lru_cache

import torch
from torch import Tensor

from model.qcnet.config import QCNetConfig
from model.qcnet.losses import qcnet_loss


@lru_cache(maxsize=8)
def _horizon_config(num_steps: int) -> QCNetConfig:
    """The one field ``qcnet_loss`` reads: one history step (the origin), then the horizon."""
    return QCNetConfig(num_historical_steps=1, num_t2m_steps=1, num_future_steps=num_steps,
                       num_recurrent_steps=1)


def aggregation_loss(outputs: dict[str, Tensor], gt: Tensor, gt_mask: Tensor
                     ) -> dict[str, Tensor]:
    """``qcnet_loss`` on the horizon: total, reg_propose, reg_refine, cls (scalars).

    Args:
        outputs: loc_/scale_ propose and refine [B, K, H, 2] and pi [B, K].
        gt: [B, H, 2] ground truth in each target's frame.
        gt_mask: [B, H] bool; steps without ground truth are out of the loss, and the mixture
            term needs the last step (as the base's ``predict_mask[:, -1]``).
    """
    b, h = gt_mask.shape
    # Whatever a missing step holds (zeros, NaN) must not reach the masked sums.
    gt = torch.where(gt_mask[..., None], gt, 0.0)
    batch = {
        "agent__position": torch.cat([gt.new_zeros(b, 1, 2), gt], dim=1),
        "agent__heading": gt.new_zeros(b, h + 1),
        "agent__predict_mask": torch.cat([gt_mask.new_zeros(b, 1), gt_mask], dim=1),
    }
    return qcnet_loss(outputs, batch, _horizon_config(h))

"""TempEns on mmTransformer: the M frames' proposal features, combined, through a new head.

mmTransformer decodes each trajectory proposal from its feature [2H] alone
(``ProposalHead``), so the aggregation needs nothing of the scene: per proposal index it
combines the target's features of the valid frames (``add``: their sum, the paper's eq. 4;
``mean``: their average) and decodes the result with a proposal head started from the
base's. Fed the latest frame alone (``--input latest``) it starts as the base itself.
Training is the base's region-based loss (``model.mmtrans.losses``) on the evaluated steps.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from model.aggregation.batch import CacheBatch
from model.mmtrans.checkpoint import mmtrans_hparams
from model.mmtrans.config import MMTransConfig
from model.mmtrans.losses import region_loss
from model.mmtrans.proposal_head import ProposalHead

AGGREGATIONS: tuple[str, ...] = ("add", "mean")


class ProposalAggregation(nn.Module):
    """Cached proposal features of M frames -> K trajectories and logits over the horizon.

    Args:
        config: the base's configuration.
        agg: one of ``AGGREGATIONS``.
        horizon: the evaluated part of the F predicted steps (``variant.horizon_slice`` of
            the latest step).
        regions: the base's M training regions [M, 2] (its checkpoint's), for the loss.
    """

    def __init__(self, config: MMTransConfig, agg: str, horizon: slice, regions: Tensor):
        super().__init__()
        if agg not in AGGREGATIONS:
            raise ValueError(f"unknown aggregation {agg!r} for mmtrans; choose one of "
                             f"{AGGREGATIONS}")
        self.config, self.agg, self.horizon = config, agg, horizon
        self.head = ProposalHead(config)
        # Part of the base's hyperparameters, not of the weights.
        self.register_buffer("regions", regions.float().clone(), persistent=False)

    @property
    def base_hparams(self) -> dict:
        """The base's ``hyper_parameters`` (a cache's ``base_hparams``)."""
        return mmtrans_hparams(self.config, self.regions)

    def forward(self, batch: CacheBatch) -> dict[str, Tensor]:
        return self.aggregate_decode(batch.mode_queries, batch.frame_mask)

    def aggregate_decode(self, features: Tensor, frame_mask: Tensor) -> dict[str, Tensor]:
        """features [B, M, K, 2H], frame_mask [B, M] -> mode_queries [B, K, 2H] (the combined
        features), loc_refine [B, K, H, 2] in each target's latest frame, pi [B, K]."""
        valid = frame_mask[:, :, None, None]
        combined = torch.where(valid, features, 0.0).sum(dim=1)
        if self.agg == "mean":
            count = frame_mask.sum(dim=1).clamp(min=1).to(combined.dtype)
            combined = combined / count[:, None, None]
        trajectories, logits = self.head(combined)
        return {"mode_queries": combined, "loc_refine": trajectories[:, :, self.horizon],
                "pi": logits}

    def loss(self, out: dict[str, Tensor], gt: Tensor, gt_mask: Tensor) -> dict[str, Tensor]:
        """The region-based loss on the horizon: total, reg, cls (scalars)."""
        gt = torch.where(gt_mask[..., None], gt, 0.0)  # a missing step may hold anything
        losses = region_loss(out["loc_refine"], out["pi"], gt, gt_mask, self.regions)
        return {k: v for k, v in losses.items() if k != "chosen"}

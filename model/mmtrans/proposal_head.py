"""Proposal head: a trajectory and a confidence logit from each proposal feature."""

from __future__ import annotations

from torch import Tensor, nn

from model.mmtrans.config import MMTransConfig
from model.mmtrans.transformer import FeedForward


class ProposalHead(nn.Module):
    """Regression MLP (per-step displacements, cumulated) and confidence MLP, in parallel."""

    def __init__(self, config: MMTransConfig) -> None:
        super().__init__()
        d, r = config.proposal_dim, config.head_dim
        self.future_steps = config.future_steps
        self.trajectory = nn.Sequential(
            nn.Linear(d, 2 * r),
            nn.LayerNorm(2 * r),
            nn.ReLU(),
            nn.Linear(2 * r, r),
            nn.Linear(r, 2 * config.future_steps),
        )
        self.confidence_ff = FeedForward(d, 2 * d, config.dropout)
        self.confidence = nn.Sequential(nn.Linear(d, r), nn.Linear(r, 1))

    def forward(self, features: Tensor) -> tuple[Tensor, Tensor]:
        """Proposal features [..., K, 2H] -> trajectories [..., K, F, 2], logits [..., K]."""
        steps = self.trajectory(features).unflatten(-1, (self.future_steps, 2))
        logits = self.confidence(self.confidence_ff(features)).squeeze(-1)
        return steps.cumsum(dim=-2), logits

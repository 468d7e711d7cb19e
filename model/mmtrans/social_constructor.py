"""Social constructor: one token per agent from its proposals, attended over the agents."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from model.mmtrans.config import MMTransConfig
from model.mmtrans.transformer import TransformerEncoder
from model.qcnet.layers import MLPLayer


class SocialConstructor(nn.Module):
    """Social transformer: summarise each agent's K proposals, fuse its position, encode
    over the agents of the scene. Padded agents are masked as keys."""

    def __init__(self, config: MMTransConfig) -> None:
        super().__init__()
        h, s = config.hidden_dim, config.summary_dim
        self.proposal_summary = MLPLayer(config.num_modes * h, s, s)
        self.position_fusion = MLPLayer(config.position_dim + s, h, h)
        self.encoder = TransformerEncoder(config.num_social_layers, h, config.ff_dim,
                                          config.num_heads, config.dropout)

    def forward(self, proposals: Tensor, position_features: Tensor, agent_mask: Tensor) -> Tensor:
        """proposals [B, A, K, H], position_features [B, A, P], agent_mask [B, A]
        -> social features [B, A, H]."""
        summary = self.proposal_summary(proposals.flatten(-2))
        tokens = self.position_fusion(torch.cat([position_features, summary], dim=-1))
        return self.encoder(tokens, agent_mask)

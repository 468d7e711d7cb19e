"""Map aggregator: lanes encoded together, then attended to by every agent's proposals."""

from __future__ import annotations

import math

from torch import Tensor, nn

from model.mmtrans.config import MMTransConfig
from model.mmtrans.lane_subgraph import LaneSubgraph
from model.mmtrans.transformer import TransformerDecoder, TransformerEncoder


class MapAggregator(nn.Module):
    """Lane transformer: subgraph features -> lane encoder (over the scene's lanes) -> lane
    decoder whose queries are the motion proposals. Padded lanes are masked as keys."""

    def __init__(self, config: MMTransConfig) -> None:
        super().__init__()
        h = config.hidden_dim
        self.scale = math.sqrt(h)
        self.lane_subgraph = LaneSubgraph(config)
        self.lane_embedding = nn.Linear(config.lane_feature_dim, h)
        layers = (config.ff_dim, config.num_heads, config.dropout)
        self.encoder = TransformerEncoder(config.num_lane_layers, h, *layers)
        self.decoder = TransformerDecoder(config.num_lane_layers, h, *layers)

    def encode_lanes(self, lanes: Tensor, lane_mask: Tensor) -> Tensor:
        """Centerlines [B, L, P, lane_point_dim], lane_mask [B, L] -> lane memory [B, L, H]."""
        tokens = self.lane_embedding(self.lane_subgraph(lanes)) * self.scale
        return self.encoder(tokens, lane_mask)

    def forward(self, proposals: Tensor, lanes: Tensor, lane_mask: Tensor) -> Tensor:
        """proposals [B, A, K, H], lanes [B, L, P, C], lane_mask [B, L] -> [B, A, K, H]."""
        memory = self.encode_lanes(lanes, lane_mask)
        return self.decoder(proposals, memory.unsqueeze(1), lane_mask.unsqueeze(1))

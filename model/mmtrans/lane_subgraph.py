"""Lane subgraph: each lane's centerline vectors pooled into one feature (VectorNet style)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from model.mmtrans.config import MMTransConfig


def lane_vectors(lanes: Tensor) -> Tensor:
    """Centerline points [..., P, C] (x, y, attributes) -> vectors [..., P - 1, C + 2].

    Each vector is its start x, y, end x, y and the end point's attributes.
    """
    return torch.cat([lanes[..., :-1, :2], lanes[..., 1:, :2], lanes[..., 1:, 2:]], dim=-1)


class VectorLayer(nn.Module):
    """``Linear -> LayerNorm -> ReLU`` on each vector."""

    def __init__(self, input_dim: int, width: int) -> None:
        super().__init__()
        self.linear = nn.Linear(input_dim, width)
        self.norm = nn.LayerNorm(width)

    def forward(self, x: Tensor) -> Tensor:
        """[..., input_dim] -> [..., width]."""
        return torch.relu(self.norm(self.linear(x)))


class LaneSubgraph(nn.Module):
    """Vector layers, each followed by concatenating the lane's max-pooled vector feature.

    Lanes are independent of each other: a padded lane changes nothing but its own row.
    """

    def __init__(self, config: MMTransConfig) -> None:
        super().__init__()
        width = config.subgraph_width
        dims = [config.lane_vector_dim] + [2 * width] * (config.num_subgraph_layers - 1)
        self.layers = nn.ModuleList(VectorLayer(d, width) for d in dims)

    def forward(self, lanes: Tensor) -> Tensor:
        """Centerlines [B, L, P, lane_point_dim] -> lane features [B, L, 2 * subgraph_width]."""
        x = lane_vectors(lanes)
        for layer in self.layers:
            x = layer(x)
            x = torch.cat([x, x.amax(dim=-2, keepdim=True).expand_as(x)], dim=-1)
        return x.amax(dim=-2)

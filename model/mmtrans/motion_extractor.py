"""Motion extractor: each agent's history, read by the K proposal queries."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from model.mmtrans.config import MMTransConfig
from model.mmtrans.transformer import TransformerDecoder, TransformerEncoder, sinusoidal_table
from model.qcnet.layers import MLPLayer


class MotionExtractor(nn.Module):
    """Trajectory transformer: encode the history steps, decode the proposal queries from
    them, then fuse in the agent's embedded position. Agents are independent here."""

    def __init__(self, config: MMTransConfig) -> None:
        super().__init__()
        h = config.hidden_dim
        self.scale = math.sqrt(h)
        self.step_embedding = nn.Linear(config.motion_dim, h)
        self.register_buffer("step_encoding", sinusoidal_table(config.motion_steps, h),
                             persistent=False)
        self.step_drop = nn.Dropout(config.dropout)
        layers = (config.ff_dim, config.num_heads, config.dropout)
        self.encoder = TransformerEncoder(config.num_motion_layers, h, *layers)
        self.decoder = TransformerDecoder(config.num_motion_layers, h, *layers)
        self.position_fusion = MLPLayer(config.position_dim + h, h, h)

    def forward(self, history: Tensor, queries: Tensor, position_features: Tensor) -> Tensor:
        """history [B, A, T-1, motion_dim], queries [K, H], position_features [B, A, P]
        -> motion proposals [B, A, K, H]."""
        steps = self.step_embedding(history) * self.scale + self.step_encoding
        memory = self.encoder(self.step_drop(steps), None)
        b, a = history.shape[:2]
        k = queries.shape[0]
        motion = self.decoder(queries.expand(b, a, k, -1), memory, None)
        position = position_features.unsqueeze(2).expand(-1, -1, k, -1)
        return self.position_fusion(torch.cat([position, motion], dim=-1))

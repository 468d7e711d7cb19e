"""Two-layer MLP with a LayerNorm in between (spec section 2.3)."""

from __future__ import annotations

from torch import Tensor, nn


class MLPLayer(nn.Module):
    """``Linear -> LayerNorm -> ReLU -> Linear``; keys ``mlp.0``, ``mlp.1``, ``mlp.3``."""

    def __init__(self, input_dim: int, hidden_dim: int, output_dim: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(input_dim, hidden_dim),
            nn.LayerNorm(hidden_dim),
            nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, output_dim),
        )

    def forward(self, x: Tensor) -> Tensor:
        """[..., input_dim] -> [..., output_dim]."""
        return self.mlp(x)

"""mmTransformer hyperparameters: the released Argoverse 1 model by default."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class MMTransConfig:
    """Sizes of the stacked transformers (Liu et al., CVPR 2021).

    Defaults are the public release: its ``config/demo.py`` (``history_num_frames`` 20,
    ``future_num_frames`` 30, ``queries`` 6, ``in_channels`` 4, ``lane_channels`` 7,
    ``subgraph_width`` 32, ``num_subgraph_layres`` 2) and the constants its ``STF`` fixes in
    code (d_model 128, d_ff 256, 2 heads, 2 layers per transformer, position embedding 64,
    proposal summary 128, head widths 128, dropout 0).
    """

    history_steps: int = 20
    """Observed frames T; the model reads the T - 1 steps between consecutive frames."""
    future_steps: int = 30
    num_modes: int = 6
    """K, the number of trajectory proposals (learned queries)."""
    motion_dim: int = 4
    """Per history step: dx, dy, timestamp, both-frames-observed flag."""
    lane_point_dim: int = 5
    """Per centerline point: x, y and three lane attributes."""
    subgraph_width: int = 32
    num_subgraph_layers: int = 2
    hidden_dim: int = 128
    ff_dim: int = 256
    num_heads: int = 2
    position_dim: int = 64
    summary_dim: int = 128
    num_motion_layers: int = 2
    num_lane_layers: int = 2
    num_social_layers: int = 2
    head_dim: int = 128
    """Width of the regression and confidence heads' hidden layers."""
    dropout: float = 0.0

    def __post_init__(self) -> None:
        if self.hidden_dim % self.num_heads:
            raise ValueError(f"hidden_dim={self.hidden_dim} is not a multiple of "
                             f"num_heads={self.num_heads}")
        if self.history_steps < 2 or self.future_steps < 1 or self.num_modes < 1:
            raise ValueError("need history_steps >= 2, future_steps >= 1, num_modes >= 1")
        if self.lane_point_dim < 2:
            raise ValueError("lane points carry at least x and y")

    @property
    def motion_steps(self) -> int:
        """Steps the motion extractor reads (T - 1)."""
        return self.history_steps - 1

    @property
    def lane_vector_dim(self) -> int:
        """Per lane vector: start x, y, end x, y and the end point's attributes."""
        return 2 + self.lane_point_dim

    @property
    def lane_feature_dim(self) -> int:
        """Lane subgraph output (the public ``enc_dim``)."""
        return 2 * self.subgraph_width

    @property
    def proposal_dim(self) -> int:
        """Proposal features: social context and lane-aware proposal, concatenated."""
        return 2 * self.hidden_dim

    @classmethod
    def from_public(cls, cfg: Mapping[str, Any]) -> MMTransConfig:
        """From the public ``model`` config dict (``config/demo.py``); checks what it implies."""
        config = cls(
            history_steps=int(cfg["history_num_frames"]),
            future_steps=int(cfg["future_num_frames"]),
            num_modes=int(cfg["queries"]),
            motion_dim=int(cfg["in_channels"]),
            lane_point_dim=int(cfg["lane_channels"]) - 2,
            subgraph_width=int(cfg["subgraph_width"]),
            num_subgraph_layers=int(cfg["num_subgraph_layres"]),
        )
        if int(cfg["enc_dim"]) != config.lane_feature_dim:
            raise ValueError(f"enc_dim={cfg['enc_dim']} must be 2 * subgraph_width "
                             f"= {config.lane_feature_dim}")
        if int(cfg["out_channels"]) != 2 * config.future_steps:
            raise ValueError(f"out_channels={cfg['out_channels']} must be 2 * "
                             f"future_num_frames = {2 * config.future_steps}")
        return config

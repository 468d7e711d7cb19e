"""Helpers of the mmTransformer tests: the parity fixture, read in place, and random scenes."""

from __future__ import annotations

import io
import lzma
from pathlib import Path

import torch

from model.mmtrans import MMTransConfig

FIXTURE = Path(__file__).resolve().parents[2] / "fixtures" / "mmtrans-parity"
CHECKPOINT = FIXTURE / "mmtrans_av1_random.pt.xz"

#: A small configuration for the unit tests (every size differs, to catch a mixed-up one).
SMALL = MMTransConfig(
    history_steps=6, future_steps=4, num_modes=3, subgraph_width=5, num_subgraph_layers=2,
    hidden_dim=12, ff_dim=20, num_heads=3, position_dim=7, summary_dim=9,
    num_motion_layers=1, num_lane_layers=2, num_social_layers=1, head_dim=11,
)


def load_public_state_dict() -> dict[str, torch.Tensor]:
    """The fixture's random checkpoint: the public model's ``state_dict``."""
    return torch.load(io.BytesIO(lzma.decompress(CHECKPOINT.read_bytes())))["state_dict"]


def random_scene(config: MMTransConfig, batch: int, agents: int, lanes: int, points: int = 10,
                 seed: int = 0) -> dict[str, torch.Tensor]:
    """Keyword arguments of ``MMTransformer.forward``: random values, every row real."""
    gen = torch.Generator().manual_seed(seed)
    history = torch.randn(batch, agents, config.motion_steps, config.motion_dim, generator=gen)
    return {
        "history": history,
        "position": torch.randn(batch, agents, 2, generator=gen) * 10.0,
        "lanes": torch.randn(batch, lanes, points, config.lane_point_dim, generator=gen) * 10.0,
        "agent_mask": torch.ones(batch, agents, dtype=torch.bool),
        "lane_mask": torch.ones(batch, lanes, dtype=torch.bool),
    }


def randomise(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Random weights everywhere (LayerNorms too), in eval mode."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for param in model.parameters():
            param.copy_(torch.randn(param.shape, generator=gen) * 0.3)
    return model.eval()

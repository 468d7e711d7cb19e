"""mmTransformer: motion extractor, map aggregator and social constructor, stacked."""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import torch
from torch import Tensor, nn

from model.errors import InputError
from model.mmtrans.config import MMTransConfig
from model.mmtrans.keys import POSITIONAL_TABLE_KEY, convert_public_state_dict
from model.mmtrans.map_aggregator import MapAggregator
from model.mmtrans.motion_extractor import MotionExtractor
from model.mmtrans.proposal_head import ProposalHead
from model.mmtrans.social_constructor import SocialConstructor
from model.qcnet.layers import MLPLayer


class MMTransOutput(NamedTuple):
    """What ``MMTransformer`` returns; every agent row, padded ones included."""

    trajectories: Tensor
    """[B, A, K, F, 2]: cumulated per-step displacements in the scene frame."""
    confidences: Tensor
    """[B, A, K]: softmax of ``logits`` over the K proposals."""
    logits: Tensor
    """[B, A, K]: confidence logits."""
    proposal_features: Tensor
    """[B, A, K, 2H]: what the head decodes from (social context, lane-aware proposal)."""


class MMTransformer(nn.Module):
    """The stacked transformers with K learned proposal queries and a proposal head.

    ``propose(...)`` gives the proposal features and ``head(features)`` the trajectories and
    logits, so callers can cache, aggregate and re-decode the features. Load the public
    model's weights with ``load_public_state_dict``.
    """

    def __init__(self, config: MMTransConfig | None = None) -> None:
        super().__init__()
        config = MMTransConfig() if config is None else config
        self.config = config
        self.proposal_queries = nn.Embedding(config.num_modes, config.hidden_dim)
        self.position_embedding = MLPLayer(2, config.position_dim, config.position_dim)
        self.motion_extractor = MotionExtractor(config)
        self.map_aggregator = MapAggregator(config)
        self.social_constructor = SocialConstructor(config)
        self.head = ProposalHead(config)

    def propose(self, history: Tensor, position: Tensor, lanes: Tensor, agent_mask: Tensor,
                lane_mask: Tensor) -> Tensor:
        """Scene tensors (see ``forward``) -> proposal features [B, A, K, 2H]."""
        check_inputs(self.config, history, position, lanes, agent_mask, lane_mask)
        position_features = self.position_embedding(position)
        motion = self.motion_extractor(history, self.proposal_queries.weight, position_features)
        lane_aware = self.map_aggregator(motion, lanes, lane_mask)
        social = self.social_constructor(lane_aware, position_features, agent_mask)
        social = social.unsqueeze(2).expand_as(lane_aware)
        return torch.cat([social, lane_aware], dim=-1)

    def forward(self, history: Tensor, position: Tensor, lanes: Tensor, agent_mask: Tensor,
                lane_mask: Tensor) -> MMTransOutput:
        """One batch of scenes, in the frame of each scene's focal agent.

        history [B, A, T-1, 4]: per step between consecutive observed frames dx, dy, mean
        timestamp, both-observed flag; position [B, A, 2]: last observed positions;
        lanes [B, L, P, lane_point_dim]: centerline points (x, y, attributes);
        agent_mask [B, A], lane_mask [B, L]: True for real rows, False for padding.
        """
        features = self.propose(history, position, lanes, agent_mask, lane_mask)
        trajectories, logits = self.head(features)
        return MMTransOutput(trajectories, torch.softmax(logits, dim=-1), logits, features)

    def load_public_state_dict(self, state_dict: Mapping[str, Tensor]) -> None:
        """Load the public model's ``state_dict`` (its key names), strictly.

        Its positional table, when present, must equal ours; the modules its forward never
        calls are dropped (``model.mmtrans.keys``).
        """
        table = state_dict.get(POSITIONAL_TABLE_KEY)
        if table is not None:
            ours = self.motion_extractor.step_encoding
            if table.shape[-1] != ours.shape[-1] or table.shape[0] < ours.shape[0] or \
                    not torch.allclose(table[: ours.shape[0]].to(ours), ours, atol=1e-6):
                raise InputError(f"{POSITIONAL_TABLE_KEY} is not the sinusoidal table")
        self.load_state_dict(convert_public_state_dict(state_dict), strict=True)


def lengths_to_mask(lengths: Tensor, size: int) -> Tensor:
    """Valid counts [B] -> mask [B, size], True on each row's first ``lengths[b]`` entries."""
    return torch.arange(size, device=lengths.device) < lengths[:, None]


def public_inputs(batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """The public model's input dict (``HISTORY``, ``POS``, ``LANE``, ``VALID_LEN``) -> the
    keyword arguments of ``MMTransformer.forward``."""
    history, lanes, valid = batch["HISTORY"], batch["LANE"], batch["VALID_LEN"]
    return {
        "history": history,
        "position": batch["POS"],
        "lanes": lanes,
        "agent_mask": lengths_to_mask(valid[:, 0], history.shape[1]),
        "lane_mask": lengths_to_mask(valid[:, 1], lanes.shape[1]),
    }


def check_inputs(config: MMTransConfig, history: Tensor, position: Tensor, lanes: Tensor,
                 agent_mask: Tensor, lane_mask: Tensor) -> None:
    """Raise ``InputError`` (a ``ValueError``) unless the shapes and dtypes fit ``forward``."""

    def fail(what: str, tensor: Tensor, expected: str) -> None:
        raise InputError(f"{what} must be {expected}, got {tuple(tensor.shape)} {tensor.dtype}")

    steps = config.motion_steps
    if history.dim() != 4 or history.shape[2:] != (steps, config.motion_dim) \
            or not history.is_floating_point():
        fail("history", history, f"float [B, A, {steps}, {config.motion_dim}]")
    b, a = history.shape[:2]
    if a == 0:
        fail("history", history, "at least one agent")
    if position.shape != (b, a, 2) or position.dtype != history.dtype:
        fail("position", position, f"{history.dtype} [{b}, {a}, 2]")
    if lanes.dim() != 4 or lanes.shape[0] != b or lanes.shape[1] == 0 or lanes.shape[2] < 2 \
            or lanes.shape[3] != config.lane_point_dim or lanes.dtype != history.dtype:
        fail("lanes", lanes, f"{history.dtype} [{b}, L >= 1, P >= 2, {config.lane_point_dim}]")
    if agent_mask.shape != (b, a) or agent_mask.dtype != torch.bool:
        fail("agent_mask", agent_mask, f"bool [{b}, {a}]")
    if lane_mask.shape != lanes.shape[:2] or lane_mask.dtype != torch.bool:
        fail("lane_mask", lane_mask, f"bool [{b}, {lanes.shape[1]}]")

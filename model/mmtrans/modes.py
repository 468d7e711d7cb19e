"""mmTransformer's mode features: what its cache stores and its aggregation decoder reads.

For each target of a batch of shard windows, the K proposal features [K, 2H] the head
decodes from, the head's trajectories and logits, all in the target's own frame at the
window's current step (``model.mmtrans.scene``): the frame QCNet's outputs are cached in.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from model.mmtrans.mmtransformer import MMTransformer
from model.mmtrans.scene import SceneRules, build_scenes


class ModeFeatures(NamedTuple):
    """B targets' proposals at one frame."""

    features: Tensor  # [B, K, 2H] proposal features
    trajectories: Tensor  # [B, K, F, 2] in each target's frame
    logits: Tensor  # [B, K]
    origin: Tensor  # [B, 2] each target's position at the current step (the batch's frame)
    theta: Tensor  # [B] its heading there


@torch.inference_mode()
def mode_features(model: MMTransformer, batch: dict, targets: Tensor,
                  rules: SceneRules | None = None) -> ModeFeatures:
    """The frozen ``model`` on the scenes of agent rows ``targets`` [B] of a collated batch."""
    scenes = build_scenes(batch, model.config, targets, rules or SceneRules())
    device = next(model.parameters()).device
    out = model(*(t.to(device) for t in scenes[:5]))
    return ModeFeatures(out.proposal_features[:, 0], out.trajectories[:, 0], out.logits[:, 0],
                        scenes.origin, scenes.theta)

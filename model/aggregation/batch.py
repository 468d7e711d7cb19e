"""What the query cache hands its readers: one batch of target agents at the latest frame.

This is the contract between the cache (``pipeline.cache``), the aggregation decoder's
training (``pipeline.aggregation``) and the evaluation (``pipeline.evaluate``).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor

from model.modules.decoder import DecoderInputs


@dataclass
class CacheBatch:
    """B target agents; M frames, K modes, H evaluated steps, D hidden size.

    ``inputs`` are the base decoder's inputs at the latest frame with the B samples as its
    targets (``inputs.mask_dst`` all true), so a decoder initialised from the base and run on
    them reproduces the base's latest-frame predictions. Trajectories and ground truth are in
    each target's frame at the latest step (``inputs.pos_hist[:, -1]``,
    ``inputs.head_hist[:, -1]``) and cover the variant's evaluation interval.
    """

    inputs: DecoderInputs
    mode_queries: Tensor  # [B, M, K, D] refined mode queries of each frame, oldest first
    frame_mask: Tensor  # [B, M] bool: the base predicted this target at that frame
    traj: Tensor  # [B, M, K, H, 2] each frame's refined locations, sliced to the horizon
    pi: Tensor  # [B, M, K] each frame's mode logits
    gt: Tensor | None  # [B, H, 2] ground truth (None on the test split)
    gt_mask: Tensor | None  # [B, H] bool
    category: Tensor  # [B] AV2 track category (3 = focal)
    scenario_id: list[str]
    track_id: list[str]

    def to(self, device: torch.device | str) -> CacheBatch:
        """The same batch with its tensors on ``device``."""
        moved = {f.name: getattr(self, f.name).to(device, non_blocking=True)
                 for f in fields(self) if isinstance(getattr(self, f.name), Tensor)}
        return replace(self, inputs=self.inputs.to(device), **moved)

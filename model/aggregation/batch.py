"""What the query cache hands its readers: one batch of target agents at the latest frame.

This is the contract between the cache (``pipeline.cache``), the aggregation decoder's
training (``pipeline.aggregation``) and the evaluation (``pipeline.evaluate``).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor

from model.qcnet.modules.decoder import DecoderInputs


@dataclass
class CacheBatch:
    """B target agents; M frames, K modes, H evaluated steps, D hidden size.

    ``inputs`` (QCNet bases) are the base decoder's inputs at the latest frame with the B
    samples as its targets (``inputs.mask_dst`` all true), so a decoder initialised from the
    base and run on them reproduces the base's latest-frame predictions. Trajectories and
    ground truth are in each target's frame at the latest step (its position and heading
    there) and cover the variant's evaluation interval. For an mmTrans base the mode
    queries are its proposal features (D = 2H) and ``inputs`` is None: its decoder reads
    nothing of the scene.
    """

    inputs: DecoderInputs | None  # None from a cache of a base whose decoder reads no scene
    mode_queries: Tensor  # [B, M, K, D] refined mode queries of each frame, oldest first
    frame_mask: Tensor  # [B, M] bool: the base predicted this target at that frame
    traj: Tensor  # [B, M, K, H, 2] each frame's refined locations, sliced to the horizon
    pi: Tensor  # [B, M, K] each frame's mode logits
    gt: Tensor | None  # [B, H, 2] ground truth (None on the test split)
    gt_mask: Tensor | None  # [B, H] bool
    category: Tensor  # [B] AV2 track category (3 = focal)
    scenario_id: list[str]
    track_id: list[str]
    # The targets' city poses over their last Tm steps (QCNet's are its inputs' own).
    pos_hist: Tensor | None = None  # [B, Tm, 2]
    head_hist: Tensor | None = None  # [B, Tm]
    mask_hist: Tensor | None = None  # [B, Tm] bool

    def to(self, device: torch.device | str) -> CacheBatch:
        """The same batch with its tensors on ``device``."""
        moved = {f.name: getattr(self, f.name).to(device, non_blocking=True)
                 for f in fields(self) if isinstance(getattr(self, f.name), Tensor)}
        inputs = None if self.inputs is None else self.inputs.to(device)
        return replace(self, inputs=inputs, **moved)

    def __post_init__(self) -> None:
        if self.pos_hist is None and self.inputs is not None:
            self.pos_hist, self.head_hist = self.inputs.pos_hist, self.inputs.head_hist
            self.mask_hist = self.inputs.mask_hist

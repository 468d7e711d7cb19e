"""Windows of the shards as training batches for the base model."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from model.batch import collate
from pipeline.config import Variant
from pipeline.shards.reader import WindowDataset

# Keys the reader adds beside the model input; carried as python lists, not tensors.
META_KEYS = ("scenario_id", "current_step")


def collate_windows(scenes: Sequence[dict[str, np.ndarray]]) -> dict:
    """``model.batch.collate`` plus the windows' scenario ids and current steps."""
    meta = {k: [s[k].item() for s in scenes] for k in META_KEYS}
    batch = collate([{k: v for k, v in s.items() if k not in META_KEYS} for s in scenes])
    batch.update(meta)
    return batch


def training_frames(variant: Variant) -> tuple[int, ...]:
    """Current steps the base trains on: the standard one (T-1) and each of the M frames.

    Every one of them is a window the frozen base is later run on, so training on all of them
    matches train and test conditions and multiplies the windows per scenario.
    """
    return (variant.num_historical_steps - 1, *variant.frame_steps)


class WindowDataModule(L.LightningDataModule):
    """Train on every training frame of each train scenario; validate at the latest frame."""

    def __init__(self, shards: Path, variant: Variant, batch_size: int, num_workers: int = 0,
                 max_train_windows: int | None = None, max_val_windows: int | None = None,
                 seed: int = 0):
        super().__init__()
        self.shards, self.variant = Path(shards), variant
        self.batch_size, self.num_workers = batch_size, num_workers
        self.max_train_windows, self.max_val_windows = max_train_windows, max_val_windows
        self.seed = seed

    def setup(self, stage: str | None = None) -> None:
        self.train_set = self._limited(
            WindowDataset(self.shards, "train", self.variant, training_frames(self.variant)),
            self.max_train_windows)
        self.val_set = self._limited(
            WindowDataset(self.shards, "val", self.variant, (self.variant.latest_step,)),
            self.max_val_windows)

    def _limited(self, dataset: WindowDataset, limit: int | None):
        if limit is None or limit >= len(dataset):
            return dataset
        # A fixed random subset: deterministic, and spread over all scenarios.
        keep = np.random.default_rng(self.seed).choice(len(dataset), limit, replace=False)
        return Subset(dataset, np.sort(keep).tolist())

    def _loader(self, dataset, shuffle: bool) -> DataLoader:
        return DataLoader(dataset, batch_size=self.batch_size, shuffle=shuffle,
                          num_workers=self.num_workers, collate_fn=collate_windows,
                          persistent_workers=self.num_workers > 0,
                          generator=torch.Generator().manual_seed(self.seed))

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_set, shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_set, shuffle=False)

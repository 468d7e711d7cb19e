"""Windows of the shards as training batches for the base model."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler, Subset

from model.qcnet.batch import collate
from model.variant import Variant
from pipeline.shards.reader import WindowDataset

# Keys the reader adds beside the model input; carried as python lists, not tensors.
META_KEYS = ("scenario_id", "current_step", "total_steps")


def collate_windows(scenes: Sequence[dict[str, np.ndarray]]) -> dict:
    """``model.qcnet.batch.collate`` plus the windows' scenario ids, current steps and scenario
    lengths (lists), and ``agent__steps_left`` [A]: the steps each agent's scenario has after
    its window's current step (the loss's endpoint)."""
    meta = {k: [s[k].item() for s in scenes] for k in META_KEYS}
    batch = collate([{k: v for k, v in s.items() if k not in META_KEYS} for s in scenes])
    batch.update(meta)
    steps_left = torch.tensor(meta["total_steps"]) - 1 - torch.tensor(meta["current_step"])
    batch["agent__steps_left"] = steps_left[batch["agent__batch"]]
    return batch


def training_frames(variant: Variant) -> tuple[int, ...]:
    """Current steps the base trains on: the standard one (T-1) and each of the M frames.

    Every one of them is a window the frozen base is later run on, so training on all of them
    matches train and test conditions and multiplies the windows per scenario.
    """
    standard = variant.num_historical_steps - 1  # AV1's first frame is the standard window
    return (standard, *(c for c in variant.frame_steps if c != standard))


class EpochSubsetSampler(Sampler[int]):
    """``limit`` windows per epoch, drawn at random from all ``size``, and other windows every
    epoch.

    One seeded permutation of all ``size`` windows is cut into consecutive slices of
    ``limit``; epoch ``e`` takes slice ``e`` (wrapping around), so a budget of a few thousand
    windows per epoch sees new scenarios each epoch instead of the same ones again. Lightning
    calls ``set_epoch`` before every epoch (also after ``--resume``); without it the sampler
    counts its own passes.

    With ``groups`` (the shard of each window), an epoch's windows are interleaved over
    ``open_groups`` shards at a time: the shards in a random order, taken ``open_groups`` at a
    time, each such block's windows shuffled together. A reader that keeps ``open_groups``
    decoded shards then decodes each shard once per epoch, and every batch mixes windows of
    ``open_groups`` shards. (Keeping each shard's windows in one stretch instead made an
    epoch of a few thousand windows come from one or two shards' scenarios, and its batches
    from one: the base's data order was far from random.)
    """

    def __init__(self, size: int, limit: int, seed: int = 0,
                 groups: np.ndarray | None = None, open_groups: int = 8) -> None:
        if not 0 < limit <= size:
            raise ValueError(f"limit must be in 1..{size}, got {limit}")
        if groups is not None and len(groups) != size:
            raise ValueError(f"groups has {len(groups)} entries for {size} windows")
        if open_groups < 1:
            raise ValueError(f"open_groups must be at least 1, got {open_groups}")
        self.size, self.limit, self.seed, self.open_groups = size, limit, seed, open_groups
        self.groups = None if groups is None else np.asarray(groups)
        self.order = np.random.default_rng(seed).permutation(size)
        self.epoch = 0

    def _interleaved(self, picked: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``picked`` shuffled, within blocks of ``open_groups`` shards when there are groups."""
        mixed = rng.permutation(picked)
        if self.groups is None:
            return mixed
        groups = self.groups[mixed]
        shards = np.unique(groups)
        block = rng.permutation(shards.size) // self.open_groups  # each shard's block
        block_of = dict(zip(shards.tolist(), block.tolist(), strict=True))
        return mixed[np.argsort([block_of[g] for g in groups.tolist()], kind="stable")]

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.limit

    def __iter__(self):
        start = (self.epoch * self.limit) % self.size
        picked = np.take(self.order, np.arange(start, start + self.limit), mode="wrap")
        shuffled = self._interleaved(picked, np.random.default_rng((self.seed, self.epoch)))
        self.epoch += 1
        return iter(shuffled.tolist())


class WindowDataModule(L.LightningDataModule):
    """Train on every training frame of each train scenario; validate at the latest frame of
    the ``select_split`` scenarios (the checkpoint choice).

    ``max_train_windows`` caps the windows per epoch (other ones each epoch);
    ``max_val_windows`` validates on a fixed random subset; ``open_shards`` is how many
    decoded train shards each process keeps, and so how many shards every batch mixes.
    """

    def __init__(self, shards: Path, variant: Variant, batch_size: int, num_workers: int = 0,
                 max_train_windows: int | None = None, max_val_windows: int | None = None,
                 seed: int = 0, select_split: str = "val", open_shards: int = 8):
        super().__init__()
        self.shards, self.variant = Path(shards), variant
        self.batch_size, self.num_workers = batch_size, num_workers
        self.max_train_windows, self.max_val_windows = max_train_windows, max_val_windows
        self.seed, self.select_split, self.open_shards = seed, select_split, open_shards

    def setup(self, stage: str | None = None) -> None:
        self.train_set = WindowDataset(self.shards, "train", self.variant,
                                       training_frames(self.variant), self.open_shards)
        self.val_set = self._limited(
            WindowDataset(self.shards, self.select_split, self.variant,
                          (self.variant.latest_step,)),
            self.max_val_windows)

    def _limited(self, dataset: WindowDataset, limit: int | None):
        if limit is None or limit >= len(dataset):
            return dataset
        # A fixed random subset: deterministic, and spread over all scenarios.
        keep = np.random.default_rng(self.seed).choice(len(dataset), limit, replace=False)
        return Subset(dataset, np.sort(keep).tolist())

    def _loader(self, dataset, shuffle: bool, sampler: Sampler | None = None) -> DataLoader:
        return DataLoader(dataset, batch_size=self.batch_size, shuffle=shuffle,
                          sampler=sampler, num_workers=self.num_workers,
                          collate_fn=collate_windows, persistent_workers=self.num_workers > 0,
                          generator=torch.Generator().manual_seed(self.seed))

    def train_dataloader(self) -> DataLoader:
        size = len(self.train_set)
        limit = size if self.max_train_windows is None else min(self.max_train_windows, size)
        sampler = EpochSubsetSampler(size, limit, self.seed, groups=self.train_set.shard_of(),
                                     open_groups=self.open_shards)
        return self._loader(self.train_set, shuffle=False, sampler=sampler)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_set, shuffle=False)

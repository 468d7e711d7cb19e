"""Randomness drawn afresh at every epoch from (seed, epoch), so that a run stopped and
resumed at an epoch boundary trains the same weights as one never stopped (Lightning's
checkpoint does not hold the generators' states, and a resumed run would start their
streams again from the run's seed)."""

from __future__ import annotations

import hashlib

import lightning as L


def epoch_seed(seed: int, epoch: int) -> int:
    """A 32-bit seed for ``epoch`` of a run seeded ``seed``; runs of nearby seeds do not
    share an epoch's seed (as ``seed + epoch`` would)."""
    return int.from_bytes(hashlib.sha256(f"{seed}/{epoch}".encode()).digest()[:4], "little")


class EpochSeed(L.Callback):
    """Seeds torch, numpy and ``random`` at the start of every training epoch."""

    def __init__(self, seed: int) -> None:
        self.seed = seed

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        L.seed_everything(epoch_seed(self.seed, trainer.current_epoch), workers=True,
                          verbose=False)

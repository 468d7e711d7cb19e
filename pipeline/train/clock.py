"""A base's training time over all its sittings: a run resumed from a checkpoint carries on
the count its checkpoint saved, so a base trained across several sessions reports its whole
cost rather than the last session's."""

from __future__ import annotations

import time
from typing import Any

import lightning as L


class TrainingClock(L.Callback):
    """Seconds spent in ``fit`` (training and validation), saved in every checkpoint.

    ``from_epoch`` is the first epoch counted: 0 for a run timed from its start, else the
    epoch at which a run resumed from a checkpoint written before the clock existed.
    """

    def __init__(self) -> None:
        self.before = 0.0
        self.from_epoch: int | None = None
        self.started: float | None = None

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.started = time.perf_counter()
        if self.from_epoch is None:
            self.from_epoch = trainer.current_epoch

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.before, self.started = self.seconds(), None

    def seconds(self) -> float:
        """Seconds counted so far, this sitting's included."""
        running = 0.0 if self.started is None else time.perf_counter() - self.started
        return self.before + running

    def state_dict(self) -> dict[str, Any]:
        return {"seconds": self.seconds(), "from_epoch": self.from_epoch}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.before = float(state_dict["seconds"])
        self.from_epoch = int(state_dict["from_epoch"])

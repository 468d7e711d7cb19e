"""Resident memory per training epoch, logged beside the losses.

The reference QCNet is reported to grow from 20 to 33 GB per GPU over a run; logging the
process's resident set after every epoch makes growth visible in ``metrics.csv``.
"""

from __future__ import annotations

import resource

import lightning as L
import psutil
import torch

MIB = 2**20


def resident_mib() -> float:
    """The current process's resident set size, MiB."""
    return psutil.Process().memory_info().rss / MIB


def peak_resident_mib() -> float:
    """The current process's peak resident set size so far, MiB (``ru_maxrss`` is KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class MemoryMonitor(L.Callback):
    """Logs ``rss_mib`` and ``peak_rss_mib`` (and CUDA peaks on GPU) at each epoch's end.

    ``history`` keeps one dict per epoch, for the run's summary.
    """

    def __init__(self) -> None:
        self.history: list[dict[str, float]] = []

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        values = {"rss_mib": resident_mib(), "peak_rss_mib": peak_resident_mib()}
        if pl_module.device.type == "cuda":
            values["cuda_peak_mib"] = torch.cuda.max_memory_allocated(pl_module.device) / MIB
            values["cuda_reserved_mib"] = torch.cuda.memory_reserved(pl_module.device) / MIB
        self.history.append({"epoch": trainer.current_epoch, **values})
        for name, value in values.items():
            pl_module.log(name, value, on_step=False, on_epoch=True, sync_dist=False,
                          rank_zero_only=True)

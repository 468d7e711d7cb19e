"""The training clock carries a base's training time across resumed sittings."""

from __future__ import annotations

import time

import lightning as L
import torch

from pipeline.repro.report import training_time
from pipeline.train.clock import TrainingClock


class _Slow(L.LightningModule):
    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))

    def training_step(self, batch, batch_idx):
        time.sleep(0.05)  # so that each sitting takes a measurable time
        return (self.w - batch[0]).pow(2).mean()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def _fit(out, epochs, clock, ckpt_path=None):
    data = torch.utils.data.DataLoader(torch.utils.data.TensorDataset(torch.ones(2, 1)))
    trainer = L.Trainer(max_epochs=epochs, callbacks=[clock], logger=False,
                        enable_progress_bar=False, enable_model_summary=False,
                        default_root_dir=out)
    trainer.fit(_Slow(), data, ckpt_path=ckpt_path)
    path = out / f"after-{epochs}.ckpt"
    trainer.save_checkpoint(path)
    return path


def test_a_resumed_run_adds_its_sitting_to_the_saved_count(tmp_path):
    first = TrainingClock()
    saved = _fit(tmp_path, 1, first)
    assert first.from_epoch == 0 and first.seconds() >= 0.1
    second = TrainingClock()
    _fit(tmp_path, 3, second, ckpt_path=saved)
    assert second.from_epoch == 0
    assert second.seconds() >= first.seconds() + 0.2  # two more epochs of two steps


def test_a_checkpoint_without_a_clock_starts_the_count_at_its_epoch(tmp_path):
    saved = _fit(tmp_path, 1, L.Callback())
    clock = TrainingClock()
    _fit(tmp_path, 2, clock, ckpt_path=saved)
    assert clock.from_epoch == 1


def test_the_report_says_which_epochs_the_training_time_covers():
    assert training_time({"wall_s": 600.0}) == "10 min (its last sitting)"
    assert training_time({"wall_s": 60.0, "train_s": 1200.0, "timed_from_epoch": 0}) == "20 min"
    assert "from epoch 11 on" in training_time({"wall_s": 60.0, "train_s": 1200.0,
                                                "timed_from_epoch": 11})

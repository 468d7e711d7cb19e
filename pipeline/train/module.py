"""The base model's Lightning module: the reference loss, optimiser and validation metrics."""

from __future__ import annotations

import argparse
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import torch
from av2.datasets.motion_forecasting.data_schema import TrackCategory
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger, Logger
from torch import nn

from model.metrics import (
    collapse_flag,
    constant_velocity,
    displacement_metrics,
    mode_coverage,
    to_agent_frame,
)
from model.qcnet.config import QCNetConfig
from model.qcnet.losses import qcnet_loss
from model.qcnet.network import QCNet
from pipeline.shards.layout import SELECT_SPLIT

FOCAL = TrackCategory.FOCAL_TRACK.value  # the agents validation scores
#: Which agents training predicts: all (the reference) or AV2's scored and focal tracks.
TRAIN_AGENTS = {"all": TrackCategory.TRACK_FRAGMENT.value,  # the lowest category: every agent
                "scored": TrackCategory.SCORED_TRACK.value}
STEP_SECONDS = 0.1


@dataclass(frozen=True)
class Optimiser:
    """A training's AdamW and its cosine schedule over ``epochs``, as its Lightning
    ``hyper_parameters`` record them (``lr``, ``weight_decay``, ``T_max``)."""

    lr: float
    weight_decay: float
    epochs: int

    @classmethod
    def from_hparams(cls, hparams: Mapping[str, Any]) -> Optimiser:
        return cls(float(hparams["lr"]), float(hparams["weight_decay"]), int(hparams["T_max"]))

    def to_hparams(self) -> dict[str, Any]:
        return {"lr": self.lr, "weight_decay": self.weight_decay, "T_max": self.epochs}


def parameter_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """The reference's AdamW grouping: Linear and GRU weights decay, nothing else does.

    Each group lists its parameters in ``model.parameters()`` order, the same in every
    process, so that a resumed optimiser state lines up with its parameters.
    """
    decay = set()
    for module in model.modules():
        for name, param in module.named_parameters(recurse=False):
            if (isinstance(module, nn.Linear) and name == "weight") or (
                    isinstance(module, nn.GRU) and name.startswith("weight")):
                decay.add(param)
    # parameters() yields tied pre-norms once, so each tensor lands in exactly one group.
    params = list(model.parameters())
    return [{"params": [p for p in params if p in decay], "weight_decay": weight_decay},
            {"params": [p for p in params if p not in decay], "weight_decay": 0.0}]


def warmup_cosine(total_steps: int, warmup_steps: int):
    """The learning-rate factor of step ``i``: linear from 1/warmup to 1 over the warmup
    steps, then a cosine from 1 to 0 at ``total_steps``."""
    decay = max(total_steps - warmup_steps, 1)

    def factor(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / warmup_steps
        return 0.5 * (1 + math.cos(math.pi * min(step - warmup_steps, decay) / decay))
    return factor


class NetModule(L.LightningModule):
    """A Lightning module training ``self.net`` with AdamW; its checkpoints keep the network's
    own key names (the ``net.`` prefix is stripped on save, restored on load)."""

    net: nn.Module

    def adamw(self, lr: float, weight_decay: float, epochs: int, warmup: float | None):
        """AdamW; the reference's cosine over ``epochs``, or with ``warmup`` a linear warmup
        over that share of all steps and a cosine over the rest, stepped per batch."""
        optimizer = torch.optim.AdamW(parameter_groups(self.net, weight_decay), lr=lr)
        if warmup is None:
            scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=epochs)
            return [optimizer], [scheduler]
        total = int(self.trainer.estimated_stepping_batches)
        schedule = warmup_cosine(total, round(warmup * total))
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)
        return [optimizer], [{"scheduler": scheduler, "interval": "step"}]

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["state_dict"] = {k.removeprefix("net."): v
                                    for k, v in checkpoint["state_dict"].items()}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["state_dict"] = {f"net.{k}": v for k, v in checkpoint["state_dict"].items()}


class BaseModule(NetModule):
    """Trains a ``QCNet``; its checkpoints keep the reference's state_dict names.

    The network is held as ``self.net``; checkpoints strip that prefix so that a Lightning
    checkpoint of ours is loadable wherever a reference QCNet checkpoint is, and vice versa.
    """

    def __init__(self, hparams: dict, train_agents: str = "all", warmup: float | None = None):
        super().__init__()
        self.save_hyperparameters(hparams)
        self.config = QCNetConfig.from_hparams(dict(hparams))
        self.net = QCNet(self.config)
        if train_agents not in TRAIN_AGENTS:
            raise ValueError(f"train_agents must be one of {sorted(TRAIN_AGENTS)}")
        if warmup is not None and not 0 <= warmup < 1:
            raise ValueError(f"warmup must be a share of the steps in [0, 1), got {warmup}")
        self.min_category = TRAIN_AGENTS[train_agents]
        self.warmup = warmup

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        return self.net(batch)

    def trained_agents(self, batch: dict) -> dict:
        """``batch`` with only the agents training predicts and scores left in its predict mask.

        The decoder skips agents with nothing to predict, so leaving out AV2's unscored
        agents and track fragments makes a step faster (docs/running.md, "Training on GPUs", has
        the figures); the encoder still sees every agent.
        """
        if self.min_category == TRAIN_AGENTS["all"]:
            return batch
        keep = batch["agent__category"] >= self.min_category
        return {**batch, "agent__predict_mask": batch["agent__predict_mask"] & keep[:, None]}

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        batch = self.trained_agents(batch)
        losses = qcnet_loss(self.net(batch), batch, self.config)
        if not torch.isfinite(losses["total"]):
            raise FloatingPointError(
                f"non-finite training loss {losses['total'].item()} in batch {batch_idx}; "
                f"scenarios {sorted(set(batch['scenario_id']))}")
        n = len(batch["scenario_id"])
        for name, value in losses.items():
            self.log(f"train_{name}", value, batch_size=n, prog_bar=name == "total")
        return losses["total"]

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        batch = self.trained_agents(batch)  # the focal agents validation scores stay in
        out = self.net(batch)
        n = len(batch["scenario_id"])
        # Synced over DDP processes: every rank must see the same monitored val_minFDE, or
        # their checkpoint callbacks name and rank the checkpoints differently.
        self.log("val_loss", qcnet_loss(out, batch, self.config)["total"], batch_size=n,
                 sync_dist=True)
        for name, value in self.focal_metrics(out, batch).items():
            self.log(f"val_{name}", value.mean(), batch_size=value.numel(), sync_dist=True,
                     prog_bar=name in ("minFDE", "cv_minFDE"))

    def on_validation_epoch_end(self) -> None:
        # After the epoch's means are reduced over processes: the collapse rule reads them.
        means = self.trainer.callback_metrics
        if "val_minFDE1" not in means:
            return
        K = self.config.num_modes
        shares = torch.stack([means[f"val_win_share_{k}"].detach().cpu() for k in range(K)])
        flag = collapse_flag(float(means["val_minFDE"]), float(means["val_minFDE1"]), shares)
        for name, value in flag.items():
            self.log(f"val_{name}", float(value), sync_dist=False)

    def focal_metrics(self, out: dict, batch: dict) -> dict[str, torch.Tensor]:
        """Per focal agent: the model's metrics and a constant-velocity extrapolation's."""
        T = self.config.num_historical_steps
        focal = batch["agent__category"] == FOCAL
        mask = batch["agent__predict_mask"][:, T:]
        keep = focal & mask.any(-1)
        origin = batch["agent__position"][keep, T - 1, :2]
        heading = batch["agent__heading"][keep, T - 1]
        target = to_agent_frame(batch["agent__position"][keep, T:, :2], origin, heading)
        mask = mask[keep]
        loc, pi = out["loc_refine"][keep], out["pi"][keep]
        metrics = displacement_metrics(loc, pi, target, mask)
        coverage = mode_coverage(loc, pi, target, mask)
        metrics["minFDE1"], metrics["spread"] = coverage["minFDE1"], coverage["spread"]
        for k in range(loc.shape[1]):  # each mode's share of the wins, as a mean over agents
            metrics[f"win_share_{k}"] = (coverage["winner"] == k).to(loc.dtype)
        cv = constant_velocity(batch["agent__velocity"][keep, T - 1, :2], heading,
                               self.config.num_future_steps, STEP_SECONDS)
        one_mode = torch.zeros(len(cv), 1, device=cv.device)
        cv_metrics = displacement_metrics(cv[:, None], one_mode, target, mask)
        metrics.update({f"cv_{k}": v for k, v in cv_metrics.items() if k != "brier_minFDE"})
        return metrics

    def configure_optimizers(self):
        return self.adamw(self.config.lr, self.config.weight_decay, self.config.T_max,
                          self.warmup)


def add_trainer_arguments(parser: argparse.ArgumentParser) -> None:
    """The Lightning options every training command takes (workers, devices, resume)."""
    parser.add_argument("--num-workers", type=int, default=0, help="DataLoader workers")
    parser.add_argument("--accelerator", default="auto")
    parser.add_argument("--devices", default="auto",
                        help="Lightning devices, e.g. 8 for 8 GPUs (DDP is used when > 1)")
    parser.add_argument("--num-nodes", type=int, default=1)
    parser.add_argument("--resume", action="store_true", help="continue from the run's last.ckpt")


def add_select_argument(parser: argparse.ArgumentParser) -> None:
    """Where checkpoints are chosen: a split apart from the reported one (see ``shards
    --select-fraction``); by default ``select`` when there is one (``choose_select_split``)."""
    parser.add_argument("--select-split", default=None,
                        help="split whose latest-frame minFDE6 chooses the best epoch "
                             "(default: select, carved from train by `shards "
                             "--select-fraction`, when present; else val, with a warning)")


def choose_select_split(requested: str | None, has_select: bool, command: str
                        ) -> tuple[str, str | None]:
    """The split that chooses the epoch: ``requested``, else ``select`` when it exists, else
    val; and, for val by default, the one-line warning to print once the inputs are checked
    (an error about them comes first, alone)."""
    if requested is not None:
        return requested, None
    if has_select:
        return SELECT_SPLIT, None
    return "val", (f"tempens {command}: warning: no '{SELECT_SPLIT}' split (carve one with "
                   f"`tempens shards --select-fraction 0.1`): choosing the epoch on val, "
                   f"which a report on val will say")


def run_outputs(out: Path) -> tuple[ModelCheckpoint, list[ModelCheckpoint], list[Logger]]:
    """What a training run writes under ``out``: the top-3 checkpoints by val minFDE (the
    first item), ``checkpoints/last.ckpt`` after every epoch (both in the second item, the
    callbacks to train with), CSV logs, and TensorBoard logs when tensorboard is installed."""
    checkpoints = ModelCheckpoint(dirpath=out / "checkpoints", monitor="val_minFDE",
                                  save_top_k=3, filename="{epoch}-{val_minFDE:.3f}")
    # Lightning's save_last rewrites last.ckpt only at an epoch that enters the top 3, so a
    # run stopped after worse epochs would resume from an older one and redo them.
    latest = ModelCheckpoint(dirpath=out / "checkpoints", filename="last", save_top_k=1,
                             enable_version_counter=False)
    loggers: list[Logger] = [CSVLogger(out, name="logs")]
    try:
        from lightning.pytorch.loggers import TensorBoardLogger

        loggers.append(TensorBoardLogger(out, name="tb"))
    except ModuleNotFoundError:  # tensorboard is optional
        pass
    return checkpoints, [checkpoints, latest], loggers

"""The base model's Lightning module: the reference loss, optimiser and validation metrics."""

from __future__ import annotations

import argparse
from pathlib import Path

import lightning as L
import torch
from av2.datasets.motion_forecasting.data_schema import TrackCategory
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger, Logger
from torch import nn

from model.config import QCNetConfig
from model.losses import qcnet_loss
from model.metrics import constant_velocity, displacement_metrics, to_agent_frame
from model.qcnet import QCNet

FOCAL = TrackCategory.FOCAL_TRACK.value  # the agents validation scores
#: Which agents training predicts: all (the reference) or AV2's scored and focal tracks.
TRAIN_AGENTS = {"all": TrackCategory.TRACK_FRAGMENT.value,  # the lowest category: every agent
                "scored": TrackCategory.SCORED_TRACK.value}
STEP_SECONDS = 0.1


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


class BaseModule(L.LightningModule):
    """Trains a ``QCNet``; its checkpoints keep the reference's state_dict names.

    The network is held as ``self.net``; checkpoints strip that prefix so that a Lightning
    checkpoint of ours is loadable wherever a reference QCNet checkpoint is, and vice versa.
    """

    def __init__(self, hparams: dict, train_agents: str = "all"):
        super().__init__()
        self.save_hyperparameters(hparams)
        self.config = QCNetConfig.from_hparams(dict(hparams))
        self.net = QCNet(self.config)
        if train_agents not in TRAIN_AGENTS:
            raise ValueError(f"train_agents must be one of {sorted(TRAIN_AGENTS)}")
        self.min_category = TRAIN_AGENTS[train_agents]

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        return self.net(batch)

    def trained_agents(self, batch: dict) -> dict:
        """``batch`` with only the agents training predicts and scores left in its predict mask.

        The decoder skips agents with nothing to predict, so leaving out AV2's unscored
        agents and track fragments makes a step faster (the README's "Training on GPUs" has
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
        metrics = displacement_metrics(out["loc_refine"][keep], out["pi"][keep], target, mask)
        cv = constant_velocity(batch["agent__velocity"][keep, T - 1, :2], heading,
                               self.config.num_future_steps, STEP_SECONDS)
        one_mode = torch.zeros(len(cv), 1, device=cv.device)
        cv_metrics = displacement_metrics(cv[:, None], one_mode, target, mask)
        metrics.update({f"cv_{k}": v for k, v in cv_metrics.items() if k != "brier_minFDE"})
        return metrics

    def configure_optimizers(self):
        optimizer = torch.optim.AdamW(parameter_groups(self.net, self.config.weight_decay),
                                      lr=self.config.lr)
        scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=self.config.T_max)
        return [optimizer], [scheduler]

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["state_dict"] = {k.removeprefix("net."): v
                                    for k, v in checkpoint["state_dict"].items()}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["state_dict"] = {f"net.{k}": v for k, v in checkpoint["state_dict"].items()}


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
    --select-fraction``); the default, val, is what a user without a carved split has."""
    parser.add_argument("--select-split", default="val",
                        help="split whose latest-frame minFDE6 chooses the best epoch "
                             "(e.g. select, carved from train by `shards --select-fraction`)")


def run_outputs(out: Path) -> tuple[ModelCheckpoint, list[Logger]]:
    """What a training run writes under ``out``: top-3 and last checkpoints by val minFDE, CSV
    logs, and TensorBoard logs when tensorboard is installed."""
    checkpoints = ModelCheckpoint(dirpath=out / "checkpoints", monitor="val_minFDE",
                                  save_top_k=3, save_last=True, filename="{epoch}-{val_minFDE:.3f}")
    loggers: list[Logger] = [CSVLogger(out, name="logs")]
    try:
        from lightning.pytorch.loggers import TensorBoardLogger

        loggers.append(TensorBoardLogger(out, name="tb"))
    except ModuleNotFoundError:  # tensorboard is optional
        pass
    return checkpoints, loggers

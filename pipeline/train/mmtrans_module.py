"""mmTransformer's Lightning module: region-based training on the shard windows' focal agents,
validated with the same per-epoch metrics (``val_*``) as QCNet's ``BaseModule``."""

from __future__ import annotations

import numpy as np
import torch
from av2.datasets.motion_forecasting.data_schema import TrackCategory
from torch import Tensor

from model.errors import InputError
from model.metrics import collapse_flag, displacement_metrics, mode_coverage
from model.mmtrans.checkpoint import read_mmtrans_config
from model.mmtrans.losses import fit_regions, region_loss
from model.mmtrans.mmtransformer import MMTransformer
from model.mmtrans.scene import MMTransScenes, build_scenes
from model.variant import Variant
from pipeline.shards.reader import ShardStore
from pipeline.train.module import NetModule, Optimiser

FOCAL = TrackCategory.FOCAL_TRACK.value


def endpoint_regions(shards, split: str, variant: Variant, num_regions: int,
                     seed: int) -> torch.Tensor:
    """[M, 2] k-means regions of the split's focal endpoints, each in the focal agent's frame
    at the standard window (step T-1, its future's last step T-1+F)."""
    store = ShardStore(shards, split)
    current = variant.num_historical_steps - 1
    end = current + variant.num_future_steps
    points = []
    for index in range(len(store)):
        record = store.record(index)
        focal = record.focal_index
        if end >= record.num_steps or not record.observed[focal, [current, end]].all():
            continue
        theta = float(record.heading[focal, current])
        d = record.position[focal, end] - record.position[focal, current]
        points.append((np.cos(theta) * d[0] + np.sin(theta) * d[1],
                       -np.sin(theta) * d[0] + np.cos(theta) * d[1]))
    if len(points) < num_regions:
        raise InputError(f"{store.split_dir}: {len(points)} scenarios with a full standard "
                         f"window cannot make {num_regions} training regions")
    return fit_regions(torch.tensor(points, dtype=torch.float32), num_regions, seed=seed)


class MMTransModule(NetModule):
    """Trains an ``MMTransformer`` held as ``self.net``; checkpoints keep its own key names."""

    def __init__(self, hparams: dict, warmup: float | None = None):
        super().__init__()
        self.save_hyperparameters(hparams)
        self.config, self.regions = read_mmtrans_config(dict(hparams), "hyper_parameters")
        self.net = MMTransformer(self.config)
        self.optim = Optimiser.from_hparams(hparams)
        self.warmup = warmup

    def scenes(self, batch: dict) -> MMTransScenes:
        """The batch's focal agents with a current position and some future to score."""
        steps = self.config.history_steps
        future = batch["agent__predict_mask"][:, steps:steps + self.config.future_steps]
        targets = torch.nonzero((batch["agent__category"] == FOCAL)
                                & batch["agent__valid_mask"][:, steps - 1]
                                & future.any(-1)).flatten()
        return build_scenes(batch, self.config, targets.cpu())

    def _forward(self, batch: dict) -> tuple[MMTransScenes, Tensor, Tensor, dict]:
        """-> the scenes, the targets' trajectories [B, K, F, 2] and logits [B, K] (each
        scene's row 0), and the loss."""
        scenes = self.scenes(batch)
        out = self.net(*(t.to(self.device) for t in scenes[:5]))
        trajectories, logits = out.trajectories[:, 0], out.logits[:, 0]
        losses = region_loss(trajectories, logits, scenes.future.to(self.device),
                             scenes.future_mask.to(self.device), self.regions.to(self.device))
        return scenes, trajectories, logits, losses

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        scenes, _, _, losses = self._forward(batch)
        if not torch.isfinite(losses["total"]):
            raise FloatingPointError(f"non-finite training loss in batch {batch_idx}; "
                                     f"scenarios {sorted(set(batch['scenario_id']))}")
        for name in ("total", "reg", "cls"):
            self.log(f"train_{name}", losses[name], batch_size=len(scenes.target_rows),
                     prog_bar=name == "total")
        return losses["total"]

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        scenes, trajectories, logits, losses = self._forward(batch)
        n = len(scenes.target_rows)
        self.log("val_loss", losses["total"], batch_size=n, sync_dist=True)
        target, mask = scenes.future.to(self.device), scenes.future_mask.to(self.device)
        metrics = displacement_metrics(trajectories, logits, target, mask)
        coverage = mode_coverage(trajectories, logits, target, mask)
        metrics["minFDE1"], metrics["spread"] = coverage["minFDE1"], coverage["spread"]
        for k in range(self.config.num_modes):
            metrics[f"win_share_{k}"] = (coverage["winner"] == k).to(target.dtype)
        for name, value in metrics.items():
            self.log(f"val_{name}", value.mean(), batch_size=value.numel(), sync_dist=True,
                     prog_bar=name == "minFDE")

    def on_validation_epoch_end(self) -> None:
        means = self.trainer.callback_metrics
        if "val_minFDE1" not in means:
            return
        shares = torch.stack([means[f"val_win_share_{k}"].detach().cpu()
                              for k in range(self.config.num_modes)])
        flag = collapse_flag(float(means["val_minFDE"]), float(means["val_minFDE1"]), shares)
        for name, value in flag.items():
            self.log(f"val_{name}", float(value), sync_dist=False)

    def configure_optimizers(self):
        return self.adamw(self.optim.lr, self.optim.weight_decay, self.optim.epochs,
                          self.warmup)

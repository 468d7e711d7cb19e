"""Training the aggregation decoder on the query cache with Lightning.

Nothing here builds or runs the base encoder: a batch is a ``CacheBatch`` (the latest frame's
decoder inputs, the M frames' cached mode queries, ground truth), the decoder reads only that.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import lightning as L
import torch
from torch.utils.data import DataLoader, Dataset, IterableDataset

from model.aggregation.batch import CacheBatch
from model.aggregation.card import DecoderCard
from model.aggregation.checkpoint import build_aggregation
from model.metrics import displacement_metrics
from pipeline.cache.dataset import RankedCacheDataset
from pipeline.train.module import FOCAL, Optimiser, parameter_groups


class AggregationModule(L.LightningModule):
    """Trains the aggregation decoder a ``DecoderCard`` describes (held as ``self.net``) with
    its base's loss: QCNet's ``AggregationDecoder``, or mmTrans's ``ProposalAggregation``.

    ``hparams``: the card's (``DecoderCard.to_hparams``) and the ``Optimiser``'s, in one flat
    dict, so that Lightning's checkpoints and logs record both.
    """

    def __init__(self, hparams: Mapping[str, Any]):
        super().__init__()
        self.save_hyperparameters(dict(hparams))
        self.card = DecoderCard.from_hparams(hparams, "hyper_parameters")
        self.optim = Optimiser.from_hparams(hparams)
        self.net = build_aggregation(self.card)

    def forward(self, batch: CacheBatch) -> dict[str, torch.Tensor]:
        return self.net(batch)

    def training_step(self, batch: CacheBatch, batch_idx: int) -> torch.Tensor:
        losses = self.net.loss(self.net(batch), batch.gt, batch.gt_mask)
        if not torch.isfinite(losses["total"]):
            raise FloatingPointError(
                f"non-finite training loss {losses['total'].item()} in batch {batch_idx}; "
                f"scenarios {sorted(set(batch.scenario_id))}")
        n = len(batch.track_id)
        for name, value in losses.items():
            self.log(f"train_{name}", value, batch_size=n, prog_bar=name == "total")
        return losses["total"]

    def validation_step(self, batch: CacheBatch, batch_idx: int) -> None:
        out = self.net(batch)
        n = len(batch.track_id)
        self.log("val_loss", self.net.loss(out, batch.gt, batch.gt_mask)["total"],
                 batch_size=n, sync_dist=True)
        metrics = self.focal_metrics(out, batch)
        if not metrics["minFDE"].numel():  # an empty mean would poison the epoch's average
            return
        for name, value in metrics.items():
            self.log(f"val_{name}", value.mean(), batch_size=value.numel(), sync_dist=True,
                     prog_bar=name in ("minFDE", "single_minFDE"))

    def focal_metrics(self, out: dict, batch: CacheBatch) -> dict[str, torch.Tensor]:
        """Per scored sample: the method's metrics and the single-frame baseline's (the base's
        cached latest-frame trajectories and logits). The focal agents are scored, or with
        ``select_agents`` "cached" every agent the selection cache holds."""
        scored = batch.category == FOCAL
        if self.card.select_agents == "cached":
            scored = torch.ones_like(scored)
        keep = scored & batch.gt_mask.any(dim=-1)
        gt, mask = batch.gt[keep], batch.gt_mask[keep]
        metrics = displacement_metrics(out["loc_refine"][keep], out["pi"][keep], gt, mask)
        single = displacement_metrics(batch.traj[keep, -1], batch.pi[keep, -1], gt, mask)
        metrics.update({f"single_{k}": v for k, v in single.items()})
        return metrics

    def configure_optimizers(self):
        optimizer = torch.optim.AdamW(parameter_groups(self.net, self.optim.weight_decay),
                                      lr=self.optim.lr)
        scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer,
                                                               T_max=self.optim.epochs)
        return [optimizer], [scheduler]


class CacheDataModule(L.LightningDataModule):
    """Ready batches (``CacheBatch``) for training and validation.

    Either dataset may be a ``RankedCacheDataset`` (the query cache; told its rank and epoch
    here) or any dataset of ``CacheBatch`` objects, such as a list.
    """

    def __init__(self, train: Dataset | Sequence[CacheBatch],
                 val: Dataset | Sequence[CacheBatch], num_workers: int = 0, seed: int = 0):
        super().__init__()
        self.train, self.val = train, val
        self.num_workers, self.seed = num_workers, seed

    def _loader(self, dataset, shuffle: bool) -> DataLoader:
        if isinstance(dataset, RankedCacheDataset):
            dataset.rank, dataset.world_size = self.trainer.global_rank, self.trainer.world_size
            # The Trainer reloads the loaders every epoch, so the epoch is always current.
            dataset.set_epoch(self.trainer.current_epoch)
            shuffle = False  # the dataset shuffles itself
        elif isinstance(dataset, IterableDataset):
            shuffle = False
        return DataLoader(dataset, batch_size=None, shuffle=shuffle, num_workers=self.num_workers,
                          generator=torch.Generator().manual_seed(self.seed))

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train, shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val, shuffle=False)

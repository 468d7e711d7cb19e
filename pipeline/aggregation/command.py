"""``tempens train-agg``: train the aggregation decoder on the query cache with Lightning.

Reads ``<cache>/<variant>/{train,val}.zarr`` and, for the initial weights, the decoder half of
the base checkpoint the cache was built with; the base is never run. The run folder gets
Lightning checkpoints (top 3 by val minFDE, and last), CSV logs, ``metrics.json`` and the final
``agg.ckpt`` (the best epoch), which records the base checkpoint's sha256 and the caches'
fingerprints.

``--input model|dual`` trains on a model ensemble instead (``pipeline.ensemble.cache``): the
``--base-ckpt`` and ``--cache`` are the primary's (its scene encoding, its decoder weights to
start from, its ground truth), ``--ensemble-base-ckpts`` the other members, whose caches are
found under ``--ensemble-cache`` as ``cache-ensemble`` wrote them. ``agg.ckpt`` then also
records every member's base sha256 and cache fingerprints.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import shutil
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import lightning as L
import torch
from torch import Tensor

from model.aggregation.card import ENSEMBLE_INPUTS, INPUTS, DecoderCard
from model.aggregation.checkpoint import init_from_base, read_base_decoder, save_aggregation
from model.aggregation.decoder import AGGREGATIONS, INJECTIONS
from model.aggregation.proposal import AGGREGATIONS as MMTRANS_AGGS
from model.base import QCNET
from model.checkpoint import read_checkpoint, sha256_file
from model.errors import InputError
from model.variant import Variant, get_variant
from pipeline.aggregation.module import AggregationModule, CacheDataModule
from pipeline.cache.dataset import RankedCacheDataset
from pipeline.cache.reader import QueryCache, cache_fingerprint
from pipeline.cache.store import cache_path
from pipeline.ensemble.cache import open_ensemble
from pipeline.ensemble.dataset import EnsembleCacheDataset
from pipeline.ensemble.members import add_ensemble_arguments, member_cache_root, member_name
from pipeline.files import atomic_write
from pipeline.options import add_base_ckpt, add_cache, add_variant, data_path, spec_from_args
from pipeline.shards.layout import SELECT_SPLIT
from pipeline.train.module import (
    Optimiser,
    add_select_argument,
    add_trainer_arguments,
    choose_select_split,
    run_outputs,
)
from pipeline.train.quiet import quiet_training

# The paper's fine-tuning recipe: half the base's learning rate, 8 epochs, AdamW with the
# base's weight decay and cosine annealing, batch 32.
AGG_INITS = ("standard", "zero")
SELECT_AGENTS = ("focal", "cached")
DEFAULTS = {"epochs": 8, "batch_size": 32, "lr": 2.5e-4, "weight_decay": 1e-4}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_variant(parser)
    parser.add_argument("--agg", default="add", choices=AGGREGATIONS)
    add_cache(parser)
    add_base_ckpt(parser, required=False,
                  help="the base the cache was built with "
                       "(default <data>/checkpoints/base-<variant>-small-s2023/base.ckpt)")
    parser.add_argument("--out", type=Path, default=None,
                        help="run folder (default <data>/checkpoints/agg-<variant>-<agg>, "
                             "agg-<variant>-<input>-<agg> for an ensemble)")
    parser.add_argument("--input", choices=INPUTS, default="temporal",
                        help="temporal: the base's M frames; model: the mean over the ensemble's "
                             "bases at the latest frame; dual: that mean at every frame; "
                             "latest: the latest frame alone (a control for temporal)")
    add_ensemble_arguments(parser)
    parser.add_argument("--seed", type=int, default=2023)
    parser.add_argument("--epochs", type=int, default=DEFAULTS["epochs"])
    parser.add_argument("--batch-size", type=int, default=DEFAULTS["batch_size"])
    parser.add_argument("--lr", type=float, default=DEFAULTS["lr"])
    parser.add_argument("--weight-decay", type=float, default=DEFAULTS["weight_decay"])
    parser.add_argument("--max-train-samples", type=int, default=None,
                        help="train on at most about this many samples per epoch")
    parser.add_argument("--agg-init", choices=AGG_INITS, default="standard",
                        help="cross_attn's aggregation layer: standard (its usual init) or "
                             "zero (post-norm gains 0: starts as the identity; they barely "
                             "open at the paper's learning rate, docs/repro.md)")
    parser.add_argument("--inject", choices=INJECTIONS, default="refine",
                        help="where the aggregated queries enter: refine (the paper's eq. "
                             "5-6) or propose (also the proposal's initial mode queries, "
                             "docs/propose.md)")
    parser.add_argument("--frame-dropout", type=float, default=0.0,
                        help="in training, mask each earlier frame with this probability "
                             "(the latest never; inference uses every valid frame)")
    add_select_argument(parser)
    parser.add_argument("--select-agents", choices=SELECT_AGENTS, default="focal",
                        help="whom the selection split's minFDE scores: its focal agents, or "
                             "every agent its cache holds (cache-queries --agents scored)")
    add_trainer_arguments(parser)


def open_split(root: Path, variant: Variant, split: str, base_sha: str, batch_size: int,
               num_workers: int, seed: int, max_samples: int | None = None, *,
               input: str = "temporal", members: Sequence[Path] = (),
               member_shas: Sequence[str] = ()) -> tuple[RankedCacheDataset, list[str]]:
    """The split's batches and the fingerprints of its caches (the primary's first).

    ``members`` are the other bases' cache roots (for ``input`` model or dual). Refuses a
    cache of another base and member caches that do not align with the primary's.
    """
    path = cache_path(root, variant, split)
    expect = {"variant": variant.name, "split": split, "base_sha256": base_sha}
    train = split == "train"
    options = dict(shuffle=train, seed=seed, expect=expect, num_workers=num_workers,
                   equalize=train,
                   max_batches=None if max_samples is None else math.ceil(max_samples / batch_size))
    if input == "temporal":  # the paper's path: the base's own cache, read directly
        return (RankedCacheDataset(path, batch_size, **options),
                [cache_fingerprint(QueryCache(path, expect))])
    # An ensemble wraps it: the members' caches, checked and aligned with the primary's.
    paths = [cache_path(m, variant, split) for m in members]
    fingerprints = [cache_fingerprint(c)
                    for c in open_ensemble(path, expect, paths, member_shas).caches]
    return EnsembleCacheDataset(path, batch_size, input=input, members=paths,
                                member_shas=member_shas, **options), fingerprints


def fit(card: DecoderCard, optim: Optimiser, base_state: Mapping[str, Tensor],
        data: CacheDataModule, out: Path, resume: bool = False, **trainer_args
        ) -> dict[str, float]:
    """Train the decoder ``card`` describes from the base decoder weights (or resume ``out``),
    write ``out/agg.ckpt``.

    ``trainer_args`` go to ``L.Trainer`` (accelerator, devices, max_steps, ...). Returns the
    validation metrics of the last epoch and, as ``val_minFDE_best``, the best one's.
    """
    last = out / "checkpoints" / "last.ckpt"
    resume = resume and last.exists()
    if resume:
        # Lightning would restore the weights silently; they must come from the same inputs.
        state = read_checkpoint(last, trusted=True)["hyper_parameters"]
        card.check_resumes(DecoderCard.from_hparams(state, last), last)
    else:  # a fresh start: a stopped run's epoch files would otherwise lie among this one's
        shutil.rmtree(out / "checkpoints", ignore_errors=True)
    checkpoints, saving, loggers = run_outputs(out)
    trainer_args = {"max_epochs": optim.epochs, "log_every_n_steps": 10, **trainer_args}
    with quiet_training():
        trainer = L.Trainer(callbacks=saving, logger=loggers, deterministic=True,
                            reload_dataloaders_every_n_epochs=1, **trainer_args)
        module = AggregationModule({**card.to_hparams(), **optim.to_hparams()})
        init_from_base(module.net, base_state)
        start = {} if resume else start_metrics(module, data, trainer_args)
        trainer.fit(module, datamodule=data, ckpt_path=str(last) if resume else None)
    best = checkpoints.best_model_path or str(last)
    best_module = AggregationModule.load_from_checkpoint(best, map_location="cpu",
                                                         weights_only=False)
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val_")}
    if checkpoints.best_model_score is not None:
        metrics["val_minFDE_best"] = float(checkpoints.best_model_score)
    metrics.update(start)
    if trainer.is_global_zero:  # agg.ckpt last: its presence marks the run done
        atomic_write(out / "metrics.json",
                     lambda tmp: tmp.write_text(json.dumps(metrics, indent=1, sort_keys=True)))
        save_aggregation(best_module.net, out / "agg.ckpt", card)
    return metrics


def start_metrics(module: AggregationModule, data: CacheDataModule, trainer_args: dict
                  ) -> dict[str, float]:
    """The decoder's validation metrics before its first step, as ``val_<metric>_start``:
    a copy validated by a trainer of its own, the random state put back, so the training
    that follows is the one it would be without. Single-process runs only (a second
    distributed launch is not worth it); -> {} otherwise."""
    devices, nodes = trainer_args.get("devices", 1), trainer_args.get("num_nodes", 1)
    if str(devices) != "1" or str(nodes) != "1":
        return {}
    placement = {k: trainer_args[k] for k in ("accelerator", "devices") if k in trainer_args}
    with torch.random.fork_rng():
        trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False,
                            enable_model_summary=False, deterministic=True, **placement)
        trainer.validate(copy.deepcopy(module), datamodule=data, verbose=False)
    return {f"{k}_start": float(v) for k, v in trainer.callback_metrics.items()
            if k.startswith("val_") and not k.startswith("val_single")}


@dataclass(frozen=True)
class TrainAggSpec:
    """One aggregation decoder trained from a base's query caches (train and select)."""

    cache: Path
    variant: str = "50_60"
    agg: str = "add"
    base_ckpt: Path | None = None  # default <data>/checkpoints/base-<variant>-small-s2023
    out: Path | None = None
    input: str = "temporal"
    ensemble_base_ckpts: tuple[Path, ...] = ()
    ensemble_cache: Path | None = None
    seed: int = 2023
    epochs: int = DEFAULTS["epochs"]
    batch_size: int = DEFAULTS["batch_size"]
    lr: float = DEFAULTS["lr"]
    weight_decay: float = DEFAULTS["weight_decay"]
    max_train_samples: int | None = None
    agg_init: str = "standard"
    inject: str = "refine"
    frame_dropout: float = 0.0
    select_split: str | None = None  # None: select when its cache exists, else val
    select_agents: str = "focal"
    resume: bool = False
    num_workers: int = 0
    accelerator: str = "auto"
    devices: str = "auto"
    num_nodes: int = 1


def check_input(args: TrainAggSpec) -> None:
    """An ensemble input needs other bases; the temporal one takes none."""
    if args.input not in ENSEMBLE_INPUTS and args.ensemble_base_ckpts:
        raise InputError("--ensemble-base-ckpts needs --input model or dual")
    if args.input in ENSEMBLE_INPUTS and not args.ensemble_base_ckpts:
        raise InputError(f"--input {args.input} needs --ensemble-base-ckpts")


def run(args: argparse.Namespace) -> int:
    train_agg(spec_from_args(TrainAggSpec, args))
    return 0


def train_agg(args: TrainAggSpec) -> Path:
    """Train (or resume) the decoder; -> its ``agg.ckpt`` (the best epoch on select)."""
    started = time.perf_counter()
    check_input(args)
    if not 0.0 <= args.frame_dropout < 1.0:
        raise InputError(f"--frame-dropout {args.frame_dropout}: must be in [0, 1)")
    if args.frame_dropout and args.input == "latest":
        raise InputError("--frame-dropout needs earlier frames; --input latest has none")
    variant = get_variant(args.variant)
    has_select = (cache_path(args.cache, variant, SELECT_SPLIT) / "zarr.json").is_file()
    select, warning = choose_select_split(args.select_split, has_select, "train-agg")
    args = replace(args, select_split=select)
    kind = "" if args.input == "temporal" else f"{args.input}-"
    out = args.out or data_path("checkpoints") / f"agg-{variant.name}-{kind}{args.agg}"
    final = out / "agg.ckpt"
    if final.exists() and not args.resume:
        print(f"train-agg: {final} exists, nothing to do (delete it or pass --resume)")
        return final
    base_ckpt = args.base_ckpt or (
        data_path("checkpoints") / f"base-{variant.name}-small-s2023" / "base.ckpt")
    L.seed_everything(args.seed, workers=True, verbose=False)  # keeps stderr for errors
    base_sha = sha256_file(base_ckpt)
    base, base_state = read_base_decoder(base_ckpt)
    base.check_variant(variant, base_ckpt)
    if base.kind != QCNET and (args.input in ENSEMBLE_INPUTS or args.agg not in MMTRANS_AGGS
                               or args.inject != "refine" or args.frame_dropout):
        raise InputError(f"{base_ckpt} is an {base.kind} base: train-agg runs its --agg "
                         f"{' or '.join(MMTRANS_AGGS)} with --input temporal or latest, "
                         "--inject refine and no frame dropout")
    ensemble_root = args.ensemble_cache or args.cache / "ens"
    member_shas = [sha256_file(c) for c in args.ensemble_base_ckpts]
    common = (args.cache, variant)
    ensemble = {"input": args.input, "member_shas": member_shas,
                "members": [member_cache_root(ensemble_root, c) for c in args.ensemble_base_ckpts]}
    train, train_fps = open_split(*common, "train", base_sha, args.batch_size, args.num_workers,
                                  args.seed, args.max_train_samples, **ensemble)
    val, val_fps = open_split(*common, args.select_split, base_sha, args.batch_size,
                              args.num_workers, args.seed, **ensemble)
    card = DecoderCard(
        agg=args.agg, variant=variant.name, base_hparams=base.hparams, base_sha256=base_sha,
        cache_fingerprint=train_fps[0], val_cache_fingerprint=val_fps[0], input=args.input,
        agg_init=args.agg_init, inject=args.inject, frame_dropout=args.frame_dropout,
        select_split=args.select_split, select_agents=args.select_agents,
        # What the selection split is, not just its name: its shards' fingerprint.
        select_shard_fingerprint=QueryCache(
            cache_path(args.cache, variant, args.select_split)).attrs["shard_fingerprint"],
        seed=args.seed,
        ensemble=tuple({"name": member_name(c), "base_sha256": sha, "cache_fingerprint": t,
                        "val_cache_fingerprint": v} for c, sha, t, v in zip(
                            args.ensemble_base_ckpts, member_shas, train_fps[1:], val_fps[1:],
                            strict=True)))
    if warning:
        print(warning, file=sys.stderr)
    metrics = fit(card, Optimiser(args.lr, args.weight_decay, args.epochs), base_state,
                  CacheDataModule(train, val, args.num_workers, args.seed), out,
                  resume=args.resume, accelerator=args.accelerator, devices=args.devices,
                  num_nodes=args.num_nodes)
    print(f"train-agg: {variant.name}/{kind}{args.agg} {args.epochs} epochs in "
          f"{time.perf_counter() - started:.0f} s; {args.select_split} minFDE "
          f"{metrics.get('val_minFDE_best', float('nan')):.3f} (single frame "
          f"{metrics.get('val_single_minFDE', float('nan')):.3f}) -> {final}")
    return final

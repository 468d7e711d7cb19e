"""``tempens train-base``: train a base (QCNet or mmTransformer) on the shards, with Lightning."""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import lightning as L

from model.base import BASE_KINDS, MMTRANS, QCNET
from model.checkpoint import CheckpointError, read_checkpoint
from model.errors import InputError
from model.mmtrans.checkpoint import mmtrans_hparams, read_mmtrans_config, save_mmtrans
from model.mmtrans.config import MMTransConfig
from model.qcnet.checkpoint import save_base
from model.qcnet.config import QCNetConfig
from model.variant import Variant, get_variant
from pipeline.files import atomic_copy
from pipeline.options import add_shards, add_variant, data_path
from pipeline.shards.layout import SELECT_SPLIT
from pipeline.shards.reader import ShardStore
from pipeline.train.clock import TrainingClock
from pipeline.train.data import WindowDataModule
from pipeline.train.memory import MemoryMonitor
from pipeline.train.mmtrans_module import MMTransModule, endpoint_regions
from pipeline.train.module import (
    TRAIN_AGENTS,
    BaseModule,
    Optimiser,
    add_select_argument,
    add_trainer_arguments,
    choose_select_split,
    run_outputs,
)
from pipeline.train.quiet import quiet_training
from pipeline.train.seeding import EpochSeed

# Per-configuration training defaults: `full` is the reference AV2 recipe (8 GPUs x 4),
# `small` is sized for the demo's budget on two CPU processes (`--accelerator cpu --devices
# 2`). Its windows per epoch (the total over the processes) are the budget. `warmup` (a
# share of all steps; None is the reference's per-epoch cosine) and `clip` (the gradient's
# largest norm; None: no clipping) are the recipe's schedule and clipping; docs/base.md has
# the seed study that chose them.
RECIPES = {
    "full": {"epochs": 64, "batch_size": 32, "lr": 5e-4, "max_train_windows": None,
             "train_agents": "all", "warmup": None, "clip": None},
    "small": {"epochs": 4, "batch_size": 4, "lr": 1e-3, "max_train_windows": 2600,
              "train_agents": "scored", "warmup": None, "clip": None},
}

def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_variant(parser)
    parser.add_argument("--base", default=QCNET, choices=BASE_KINDS,
                        help="the base to train: qcnet, or mmtrans (mmTransformer, the public "
                             "release's size, region-based training on the focal agents)")
    parser.add_argument("--config", default="small", choices=sorted(RECIPES))
    add_shards(parser)
    parser.add_argument("--out", type=Path, default=None,
                        help="run folder "
                             "(default <data>/checkpoints/base-<variant>-<config>-s<seed>)")
    parser.add_argument("--seed", type=int, default=2023)
    parser.add_argument("--epochs", type=int, default=None)
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument("--lr", type=float, default=None)
    parser.add_argument("--max-train-windows", type=int, default=None,
                        help="train on a fixed random subset of this many windows per epoch")
    parser.add_argument("--max-val-windows", type=int, default=None)
    parser.add_argument("--train-agents", choices=sorted(TRAIN_AGENTS), default=None,
                        help="agents the loss covers: all (the reference; full's default) or "
                             "scored (AV2's scored and focal tracks; small's default)")
    parser.add_argument("--warmup", type=float, default=None,
                        help="linear warmup over this share of all steps, then a cosine per "
                             "step (default: the configuration's; without, a cosine per epoch)")
    parser.add_argument("--clip", type=float, default=None,
                        help="clip the gradient to this norm (default: the configuration's)")
    parser.add_argument("--epoch-seeds", action="store_true",
                        help="draw each epoch's randomness (dropout) from (seed, epoch), so "
                             "that where a run was stopped and resumed does not change it")
    parser.add_argument("--open-shards", type=int, default=8,
                        help="train shards each process keeps decoded; every batch mixes "
                             "windows of this many shards (default 8)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="change an architecture hyperparameter of the configuration, e.g. "
                             "--set pl2a_radius=30 (repeatable; saved in the checkpoint)")
    parser.add_argument("--resume-from", type=Path, default=None,
                        help="a Lightning checkpoint (e.g. a committed last.ckpt) to continue "
                             "from when the run folder has no last.ckpt of its own")
    add_select_argument(parser)
    add_trainer_arguments(parser)

@dataclass(frozen=True)
class TrainBaseSpec:
    """One base training run; None fields take the configuration's recipe (``RECIPES``)."""

    shards: Path
    variant: str = "50_60"
    base: str = QCNET
    config: str = "small"
    out: Path | None = None  # default <data>/checkpoints/base-<variant>-<config>-s<seed>
    seed: int = 2023
    epochs: int | None = None
    batch_size: int | None = None
    lr: float | None = None
    max_train_windows: int | None = None
    max_val_windows: int | None = None
    train_agents: str | None = None
    warmup: float | None = None
    clip: float | None = None
    epoch_seeds: bool = False
    open_shards: int = 8
    overrides: tuple[str, ...] = field(default=(), metadata={"dest": "set"})  # NAME=VALUE
    select_split: str | None = None  # None: select when the shards have it, else val
    resume: bool = False
    resume_from: Path | None = None
    num_workers: int = 0
    accelerator: str = "auto"
    devices: str = "auto"
    num_nodes: int = 1

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> TrainBaseSpec:
        names = [f.name for f in dataclasses.fields(cls) if f.name != "overrides"]
        return cls(**{n: getattr(args, n) for n in names}, overrides=tuple(args.set))

    @property
    def run_folder(self) -> Path:
        name = f"base-{get_variant(self.variant).name}-{self.config}-s{self.seed}"
        return self.out or data_path("checkpoints") / name


def pick(given, default):
    """The option when given, else the recipe's value (0 is a value, not a default)."""
    return default if given is None else given


def hparams_for(spec: TrainBaseSpec) -> dict:
    variant = get_variant(spec.variant)
    recipe = RECIPES[spec.config]
    epochs = spec.epochs or recipe["epochs"]
    if spec.base == MMTRANS:
        return mmtrans_training_hparams(spec, variant, epochs, spec.lr or recipe["lr"])
    config = QCNetConfig.for_variant(variant, size=spec.config).with_overrides(spec.overrides)
    config = dataclasses.replace(config, lr=spec.lr or recipe["lr"], T_max=epochs)
    return dataclasses.asdict(config)


def mmtrans_training_hparams(spec: TrainBaseSpec, variant: Variant, epochs: int,
                             lr: float) -> dict:
    """An mmTransformer of the public size for ``variant``'s steps, with one training region
    per proposal fitted on the train split's endpoints (``--set`` is QCNet's only)."""
    if spec.overrides:
        raise InputError("--set changes QCNet hyperparameters; an mmtrans base has none to set")
    config = MMTransConfig(history_steps=variant.num_historical_steps,
                           future_steps=variant.num_future_steps, num_modes=variant.num_modes)
    regions = endpoint_regions(spec.shards, "train", variant, config.num_modes, spec.seed)
    return {**mmtrans_hparams(config, regions), "lr": lr,
            "weight_decay": QCNetConfig.weight_decay, "T_max": epochs}


def recipe_of(spec: TrainBaseSpec) -> dict:
    """The training recipe a run used: its configuration's defaults with the options given."""
    recipe = RECIPES[spec.config]
    return {**{k: pick(getattr(spec, k), v) for k, v in recipe.items()}, "config": spec.config,
            "seed": spec.seed, "open_shards": spec.open_shards, "devices": spec.devices,
            "epoch_seeds": spec.epoch_seeds}


def epoch_curve(out: Path) -> list[dict[str, float]]:
    """One dict per epoch of the run's validation metrics (``val_*``), from its CSV log
    (every version, so a resumed run's earlier epochs count too; a later row wins)."""
    epochs: dict[int, dict[str, float]] = {}
    # In version order: by name, version_10 would come before version_2.
    for path in sorted((out / "logs").glob("version_*/metrics.csv"),
                       key=lambda p: int(p.parent.name.removeprefix("version_"))):
        with path.open() as f:
            for row in csv.DictReader(f):
                values = {k: float(v) for k, v in row.items() if k.startswith("val_") and v}
                if values:
                    epochs.setdefault(int(row["epoch"]), {}).update(values)
    return [{"epoch": e, **epochs[e]} for e in sorted(epochs)]


def check_resumable(path: Path, hparams: dict, base: str) -> None:
    """Raise ``CheckpointError`` unless ``path`` is a Lightning training checkpoint of a
    ``base`` model with ``hparams``' architecture (its optimiser fields may differ)."""
    ckpt = read_checkpoint(path, trusted=True)  # Lightning's state holds more than tensors
    missing = [k for k in ("state_dict", "optimizer_states", "epoch", "hyper_parameters")
               if k not in ckpt]
    if missing:
        raise CheckpointError(f"{path}: not a training checkpoint to resume (no "
                              f"{', '.join(missing)}); a base.ckpt holds weights only")
    if base == MMTRANS:
        theirs, _ = read_mmtrans_config(dict(ckpt["hyper_parameters"]), path)
        ours, _ = read_mmtrans_config(hparams, "this run")
        differ = [f.name for f in dataclasses.fields(ours)
                  if getattr(ours, f.name) != getattr(theirs, f.name)]
    else:
        theirs = QCNetConfig.from_hparams(dict(ckpt["hyper_parameters"]))
        differ = QCNetConfig.from_hparams(hparams).differences(theirs)
    if differ:
        raise CheckpointError(f"{path}: its model differs from this run's in "
                              f"{', '.join(differ)}")


def resume_point(spec: TrainBaseSpec, out: Path) -> str | None:
    """The checkpoint training continues from: the run's own last.ckpt with ``--resume``,
    else ``--resume-from``, else none (a fresh run)."""
    last = out / "checkpoints" / "last.ckpt"
    if spec.resume and last.exists():
        return str(last)
    if spec.resume_from is not None:
        return str(spec.resume_from)
    return None


def adopt_logs(checkpoint: Path, out: Path) -> int:
    """Copy the CSV logs of the run folder that ``checkpoint`` (``<run>/checkpoints/x.ckpt``)
    came from into ``out/logs`` (versions ``out`` lacks); -> how many. A run continued on
    another machine from a committed checkpoint so keeps its whole learning curve."""
    adopted = 0
    for path in sorted((checkpoint.parent.parent / "logs").glob("version_*/metrics.csv")):
        target = out / "logs" / path.parent.name / path.name
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            # Atomic: under DDP every process runs this before the processes meet.
            atomic_copy(path, target)
            adopted += 1
    return adopted


def run(args: argparse.Namespace) -> int:
    train_base(TrainBaseSpec.from_args(args))
    return 0


def train_base(spec: TrainBaseSpec) -> Path:
    """Train (or resume) one base; -> its ``base.ckpt`` (the best epoch on the select split).

    A run whose ``base.ckpt`` exists is left alone unless ``spec.resume``.
    """
    started = time.perf_counter()
    select, warning = choose_select_split(
        spec.select_split, (spec.shards / SELECT_SPLIT / "manifest.json").is_file(),
        "train-base")
    spec = dataclasses.replace(spec, select_split=select)
    variant = get_variant(spec.variant)
    recipe = RECIPES[spec.config]
    out = spec.run_folder
    final = out / "base.ckpt"
    hparams = hparams_for(spec)
    if spec.resume_from is not None:
        check_resumable(spec.resume_from, hparams, spec.base)
    if final.exists() and not spec.resume:
        print(f"train-base: {final} exists, nothing to do (delete it or pass --resume)")
        return final
    L.seed_everything(spec.seed, workers=True)
    data = WindowDataModule(
        spec.shards, variant, spec.batch_size or recipe["batch_size"], spec.num_workers,
        spec.max_train_windows or recipe["max_train_windows"], spec.max_val_windows, spec.seed,
        spec.select_split, spec.open_shards)
    checkpoints, saving, loggers = run_outputs(out)
    memory = MemoryMonitor()
    clock = TrainingClock()
    epochs = Optimiser.from_hparams(hparams).epochs
    trainer = L.Trainer(max_epochs=epochs, accelerator=spec.accelerator,
                        devices=spec.devices, num_nodes=spec.num_nodes,
                        callbacks=[*saving, memory, clock,
                               *([EpochSeed(spec.seed)] if spec.epoch_seeds else [])],
                        logger=loggers, deterministic=True,
                        gradient_clip_val=pick(spec.clip, recipe["clip"]),
                        log_every_n_steps=10)
    warmup = pick(spec.warmup, recipe["warmup"])
    module_class = MMTransModule if spec.base == MMTRANS else BaseModule
    module = (MMTransModule(hparams, warmup=warmup) if spec.base == MMTRANS else
              BaseModule(hparams, train_agents=spec.train_agents or recipe["train_agents"],
                         warmup=warmup))
    start = resume_point(spec, out)
    if start is not None and spec.resume_from is not None and start == str(spec.resume_from):
        adopt_logs(spec.resume_from, out)
    if warning:
        print(warning, file=sys.stderr)
    with quiet_training():
        trainer.fit(module, datamodule=data, ckpt_path=start)
    if trainer.is_global_zero:  # the other DDP processes only trained
        last = out / "checkpoints" / "last.ckpt"
        if start is not None and not last.exists():
            # Resumed from a state that had no epoch left to run: the run folder still holds
            # its last state, for a longer schedule to continue from.
            last.parent.mkdir(parents=True, exist_ok=True)
            atomic_copy(Path(start), last)
        best = checkpoints.best_model_path
        if not best or not Path(best).exists():
            # A run resumed from a copied checkpoint may name a best file it never had here.
            print(f"train-base: the best epoch's checkpoint {best or '(none)'} is not here; "
                  f"the base is the last epoch's")
            best = str(last)
        best_module = module_class.load_from_checkpoint(best, map_location="cpu",
                                                        weights_only=False)
        if spec.base == MMTRANS:
            save_mmtrans(best_module.net, best_module.regions, final)
        else:
            save_base(best_module.net, final)
        metrics = {k: float(v) for k, v in trainer.callback_metrics.items()
                   if k.startswith("val_")}
        elapsed = time.perf_counter() - started
        best_score = checkpoints.best_model_score
        summary = {**metrics, "best_val_minFDE": None if best_score is None else float(best_score),
                   "memory_per_epoch": memory.history, "wall_s": elapsed,
                   "train_s": clock.seconds(), "timed_from_epoch": clock.from_epoch,
                   "select_split": spec.select_split,
                   "select_shard_fingerprint": ShardStore(spec.shards,
                                                          spec.select_split).fingerprint,
                   "recipe": recipe_of(spec),
                   "per_epoch": epoch_curve(out)}
        (out / "metrics.json").write_text(json.dumps(summary, indent=1, sort_keys=True))
        print(f"train-base: {spec.base} {variant.name}/{spec.config} {epochs} "
              f"epochs in "
              f"{elapsed:.0f} s; last-epoch {spec.select_split} minFDE "
              f"{metrics.get('val_minFDE', 0):.3f}"
              + (f" (constant velocity {metrics['val_cv_minFDE']:.3f})"
                 if "val_cv_minFDE" in metrics else "") + f" -> {final}")
    return final

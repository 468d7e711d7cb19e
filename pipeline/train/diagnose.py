"""``tempens diagnose-base``: how well a base's 6 modes cover the futures of a split.

The figures train-base logs every epoch (minFDE6, minFDE1, endpoint spread, each mode's
share of the wins and the collapse rule of ``model.metrics``), for any base checkpoint
after the fact: a released base, the epochs a run kept, or a run that predates them.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from model.metrics import collapse_flag
from model.qcnet.checkpoint import load_base
from model.variant import get_variant
from pipeline.files import atomic_write
from pipeline.options import add_shards, add_variant, spec_from_args
from pipeline.shards.reader import WindowDataset
from pipeline.train.command import epoch_curve
from pipeline.train.data import collate_windows
from pipeline.train.module import BaseModule

#: Seeds of one recipe count as robust when their selected minFDE6 lie within this share of
#: each other (largest / smallest - 1) and none is flagged as collapsed (docs/repro-v2.md).
SEED_SPREAD = 0.10


def add_arguments(parser: argparse.ArgumentParser) -> None:
    given = parser.add_mutually_exclusive_group(required=True)
    given.add_argument("--base-ckpt", type=Path, nargs="+",
                       help="base checkpoints (base.ckpt or a run's epoch checkpoints)")
    given.add_argument("--runs", type=Path, nargs="+",
                       help="train-base run folders of one recipe, one per seed: each one's "
                            "base.ckpt, learning curve and recipe, and the seed rule's verdict")
    add_variant(parser)
    add_shards(parser)
    parser.add_argument("--split", default="select",
                        help="split whose latest-frame windows are scored (default select)")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON")


@torch.no_grad()
def diagnose(module: BaseModule, dataset: WindowDataset, batch_size: int) -> dict:
    """The means over ``dataset``'s focal agents of ``BaseModule.focal_metrics``, and the
    collapse rule's verdict on them."""
    sums: dict[str, float] = {}
    count = 0
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size,
                                         collate_fn=collate_windows)
    for batch in tqdm(loader, desc="diagnose-base", leave=False):
        batch = module.trained_agents(batch)
        metrics = module.focal_metrics(module.net(batch), batch)
        for name, value in metrics.items():
            sums[name] = sums.get(name, 0.0) + float(value.double().sum())
        count += len(next(iter(metrics.values())))
    means = {name: total / max(count, 1) for name, total in sums.items()}
    shares = torch.tensor([means[f"win_share_{k}"] for k in range(module.config.num_modes)])
    return {**means, **collapse_flag(means["minFDE"], means["minFDE1"], shares),
            "agents": count}


def seed_verdict(figures: list[dict]) -> dict:
    """The seed rule over one recipe's runs: the spread of their minFDE6 and any flag."""
    scores = [f["minFDE"] for f in figures]
    spread = max(scores) / min(scores) - 1
    flagged = sum(bool(f["collapsed"]) for f in figures)
    return {"minFDE6_spread": spread, "flagged": flagged,
            "robust": spread <= SEED_SPREAD and flagged == 0}


@dataclass(frozen=True)
class DiagnoseSpec:
    """Bases to diagnose: ``base_ckpt`` files, or ``runs`` (one recipe's seeds)."""

    shards: Path
    variant: str = "50_60"
    base_ckpt: tuple[Path, ...] | None = None
    runs: tuple[Path, ...] | None = None
    split: str = "select"
    batch_size: int = 8
    out: Path | None = None


def run(args: argparse.Namespace) -> int:
    diagnose_bases(spec_from_args(DiagnoseSpec, args))
    return 0


def diagnose_bases(args: DiagnoseSpec) -> dict:
    """Each base's figures on ``args.split`` and, given ``runs``, the seed rule's verdict;
    -> the report (also written to ``args.out``)."""
    variant = get_variant(args.variant)
    paths = args.base_ckpt or [run / "base.ckpt" for run in args.runs]
    bases = {path: load_base(path, variant=variant) for path in paths}  # every one, first
    dataset = WindowDataset(args.shards, args.split, variant, (variant.latest_step,))
    results = {}
    for path, net in bases.items():
        module = BaseModule(net.config.to_hparams(), train_agents="scored")
        module.net = net
        figures = diagnose(module.eval(), dataset, args.batch_size)
        results[str(path)] = figures
        verdict = "COLLAPSED" if figures["collapsed"] else "covers"
        print(f"diagnose-base: {path}: minFDE6 {figures['minFDE']:.3f} minFDE1 "
              f"{figures['minFDE1']:.3f} (ratio {figures['fde6_over_fde1']:.2f}), spread "
              f"{figures['spread']:.2f} m, effective modes {figures['effective_modes']:.2f} "
              f"-> {verdict} ({figures['agents']} {args.split} agents)")
    report = {"split": args.split, "variant": variant.name, "shards": str(args.shards),
              "bases": results}
    if args.runs:
        report["runs"] = {str(run): {"curve": epoch_curve(run), "recipe": _recipe(run)}
                          for run in args.runs}
        report["seeds"] = seed_verdict(list(results.values()))
        v = report["seeds"]
        print(f"diagnose-base: {len(args.runs)} seeds: minFDE6 spread {v['minFDE6_spread']:.1%}"
              f" (rule {SEED_SPREAD:.0%}), {v['flagged']} flagged -> "
              f"{'robust' if v['robust'] else 'NOT robust'}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(args.out, lambda tmp: tmp.write_text(json.dumps(report, indent=1,
                                                                     sort_keys=True)))
    return report


def _recipe(run: Path) -> dict | None:
    """The recipe a run recorded in its metrics.json (runs before it was recorded: None)."""
    path = run / "metrics.json"
    return json.loads(path.read_text()).get("recipe") if path.is_file() else None

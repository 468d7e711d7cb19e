"""``tempens eval-val``: every method on the val split's focal agents, and the report.

Reads the val query cache (checked against the base checkpoint and the shards), runs each
trained aggregation decoder on it (no base forward: the cache holds what they read), scores
the single-frame baseline, the trajectory-level aggregations and the learned rows with av2's
metrics, and writes ``<out>/<variant>-val.{md,json}`` and figures under ``<out>/figures/``.

With ``--ensemble-base-ckpts`` the other bases' val caches (under ``--ensemble-cache``, as
``cache-ensemble`` wrote them) are read beside the primary's (``--cache``, ``--base-ckpt``),
and the report gains the model-ensemble rows: K-means over the R bases' latest-frame modes,
and the model- and dual-ensemble decoders among ``--agg-ckpts`` (the paper's Table VII).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model.aggregation.card import ENSEMBLE_INPUTS, DecoderCard
from model.aggregation.checkpoint import load_aggregation
from model.aggregation.decoder import AggregationDecoder
from model.aggregation.proposal import ProposalAggregation
from model.bases import BaseCard, base_card
from model.checkpoint import sha256_file
from model.errors import InputError
from model.variant import Variant, get_variant
from pipeline.cache.reader import QueryCache, cache_fingerprint, expected_provenance
from pipeline.cache.store import cache_path
from pipeline.ensemble.cache import EnsembleCache, open_ensemble
from pipeline.ensemble.members import add_ensemble_arguments, member_cache_root, member_name
from pipeline.evaluate.diagnostics import consistency_across, diagnose
from pipeline.evaluate.errors import EvaluationError
from pipeline.evaluate.figures import plot_case, plot_metric_bars, plot_per_frame, select_cases
from pipeline.evaluate.metrics import kept_agents
from pipeline.evaluate.report import (
    BASELINE,
    DatasetInfo,
    evaluate,
    learned_row,
    to_markdown,
    write_report,
)
from pipeline.evaluate.submission import agent_to_world
from pipeline.files import shown_path
from pipeline.options import (
    add_base_ckpt,
    add_cache,
    add_device,
    add_shards,
    add_variant,
    spec_from_args,
)
from pipeline.shards.reader import ShardStore, load_manifest

FOCAL = 3  # AV2 TrackCategory.FOCAL_TRACK: the benchmark scores focal agents only


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_variant(parser)
    parser.add_argument("--split", default="val", help="a split with ground truth")
    add_cache(parser)
    add_shards(parser)
    add_base_ckpt(parser, help="the base checkpoint the cache was built with")
    parser.add_argument("--agg-ckpts", type=Path, nargs="*", default=[],
                        help="trained aggregation decoders (agg.ckpt), one row each; model- "
                             "and dual-ensemble ones need --ensemble-base-ckpts")
    add_ensemble_arguments(parser)
    parser.add_argument("--previous-cache", type=Path, default=None,
                        help="cache root holding <variant>-lag1 (cache-queries --variant "
                             "<variant>-lag1: the frames one step earlier): adds each "
                             "decoder's consistency between t-1 and t to the diagnostics")
    parser.add_argument("--name", default=None,
                        help="report file stem (default <variant>-<split>); also prefixes "
                             "its figures")
    parser.add_argument("--av2-root", type=Path, default=None,
                        help="the AV2 folder the shards came from (labels the report)")
    parser.add_argument("--out", type=Path, default=Path("reports"))
    parser.add_argument("--batch-size", type=int, default=256)
    add_device(parser, help="where the decoders run")
    parser.add_argument("--num-figures", type=int, default=4)
    parser.add_argument("--n-resamples", type=int, default=2000)


@dataclass(frozen=True)
class EvalSpec:
    """Every method on one split of a base's query cache, and the report."""

    base_ckpt: Path
    cache: Path
    shards: Path
    variant: str = "50_60"
    split: str = "val"
    agg_ckpts: tuple[Path, ...] = ()
    ensemble_base_ckpts: tuple[Path, ...] = ()
    ensemble_cache: Path | None = None
    previous_cache: Path | None = None
    name: str | None = None
    av2_root: Path | None = None
    out: Path = Path("reports")
    batch_size: int = 256
    device: str = "cpu"
    num_figures: int = 4
    n_resamples: int = 2000


def focal_indices(cache: QueryCache, batch_size: int) -> np.ndarray:
    """Global sample indices of the cache's focal agents, in store order."""
    found = []
    for start in range(0, len(cache), batch_size):
        idx = np.arange(start, min(start + batch_size, len(cache)))
        found.append(idx[cache.read(idx).category.numpy() == FOCAL])
    return np.concatenate(found) if found else np.zeros(0, dtype=np.int64)


@dataclass
class Learned:
    """A trained decoder and the input it reads (``model.aggregation.checkpoint.INPUTS``)."""

    decoder: AggregationDecoder | ProposalAggregation
    input: str
    select_split: str = "val"  # where its checkpoint was chosen
    select_shards: str | None = None  # that split's shard fingerprint, when known


@torch.inference_mode()
def collect(cache: QueryCache | EnsembleCache, indices: np.ndarray,
            decoders: dict[str, Learned], batch_size: int, device: str = "cpu") -> dict:
    """Arrays over the focal samples: candidates, ground truth, frames, learned outputs and,
    for an ensemble of R > 1 bases, their latest-frame modes (``members/traj``
    [S, R, K, H, 2], ``members/pi`` [S, R, K]). The decoders run on ``device``."""
    for learned in decoders.values():
        learned.decoder.to(device)
    ensemble = cache if isinstance(cache, EnsembleCache) else EnsembleCache(cache)
    parts: dict[str, list] = {}
    for start in tqdm(range(0, len(indices), batch_size), desc="eval-val", unit="batch"):
        both = ensemble.read(indices[start:start + batch_size])
        batch = both.primary
        arrays = {"traj": batch.traj, "pi": batch.pi, "gt": batch.gt, "gt_mask": batch.gt_mask,
                  "frame_mask": batch.frame_mask,
                  "origin": batch.pos_hist[:, -1], "heading": batch.head_hist[:, -1],
                  "previous": batch.pos_hist[:, -2],
                  "previous_valid": batch.mask_hist[:, -2] & batch.mask_hist[:, -1]}
        if ensemble.members:
            arrays["members/traj"], arrays["members/pi"] = both.traj[:, :, -1], both.pi[:, :, -1]
        for name, learned in decoders.items():
            out = learned.decoder(both.input(learned.input).to(device))
            arrays[f"{name}/traj"], arrays[f"{name}/pi"] = out["loc_refine"], out["pi"]
        for key, value in arrays.items():
            if value is not None:  # no ground truth on the test split
                parts.setdefault(key, []).append(value.cpu().numpy())
        parts.setdefault("scenario_id", []).extend(batch.scenario_id)
        parts.setdefault("track_id", []).extend(batch.track_id)
    return {k: v if k in ("scenario_id", "track_id") else np.concatenate(v)
            for k, v in parts.items()}


def selection_shards(card: DecoderCard, cache_root: Path | None, variant: Variant) -> str | None:
    """The shard fingerprint of the split a decoder was chosen on. train-agg records it; for a
    decoder from before, it is read from ``cache_root``'s cache of that split when that is
    the very cache the decoder was selected on (the same cache fingerprint), else unknown."""
    if card.select_shard_fingerprint is not None:
        return card.select_shard_fingerprint
    if cache_root is None:
        return None
    try:
        cache = QueryCache(cache_path(cache_root, variant, card.select_split))
    except InputError:  # no such cache here, or one of other code
        return None
    if cache_fingerprint(cache) != card.val_cache_fingerprint:
        return None
    return cache.attrs["shard_fingerprint"]


def load_decoders(paths: list[Path], base_sha: str, variant: Variant,
                  member_shas: list[str] | None = None, base: BaseCard | None = None,
                  cache_root: Path | None = None) -> dict[str, Learned]:
    """Row name (``report.learned_row``) -> decoder. Refuses decoders trained on another base
    or variant (and, given the ``base`` configuration, on another architecture), and
    ensemble decoders trained with other bases than ``member_shas``. ``cache_root`` helps
    name an older decoder's selection split (``selection_shards``)."""
    decoders = {}
    for path in paths:
        decoder, card = load_aggregation(path, expect_base_sha=base_sha)
        card.check_variant(variant, path)
        if base is not None:
            card.check_fits(base, variant, path)
        if card.input in ENSEMBLE_INPUTS:
            if not member_shas:
                raise EvaluationError(f"{path}: a {card.input}-ensemble decoder; pass "
                                      "its other bases with --ensemble-base-ckpts")
            card.check_ensemble([{"base_sha256": s} for s in member_shas], path)
        name = learned_row(card.input, card.agg, card.agg_init)
        if name in decoders:
            raise EvaluationError(f"{path}: a second decoder for the row {name}")
        decoders[name] = Learned(decoder, card.input, card.select_split,
                                 selection_shards(card, cache_root, variant))
    return decoders


def draw_cases(out: Path, arrays: dict, evaluation, store: ShardStore, variant: Variant,
               method: str, n: int, prefix: str) -> list[Path]:
    """Fig. 6-like cases: scenarios the baseline misses and ``method`` hits."""
    kept = np.flatnonzero(evaluation.kept)
    chosen = select_cases(evaluation.rows[BASELINE]["minFDE6"],
                          evaluation.rows[method]["minFDE6"], n)
    row_of = {sid: i for i, sid in enumerate(store.scenario_ids)}
    paths = []
    for j in chosen:
        i = kept[j]
        sid, origin, heading = arrays["scenario_id"][i], arrays["origin"][i], arrays["heading"][i]
        record = store.record(row_of[sid])

        def world(loc, origin=origin, heading=heading):
            return agent_to_world(loc, origin, heading)

        lanes = np.split(record.lane_points[:, :2], np.cumsum(record.lane_counts.ravel())[:-1])
        track = list(record.track_id).index(arrays["track_id"][i])
        start, _ = variant.window(variant.latest_step)
        seen = record.observed[track, start:variant.latest_step + 1]
        history = record.position[track, start:variant.latest_step + 1][seen]
        gt = world(arrays["gt"][i])[arrays["gt_mask"][i]]
        path = out / "figures" / f"{prefix}-case-{sid[:8]}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        plot_case(path, lanes[2::3], history, gt, world(arrays["traj"][i, -1]),
                  world(arrays[f"{method}/traj"][i]), world(arrays["traj"][i].reshape(
                      -1, *arrays["traj"].shape[-2:])), title=f"{sid} ({method})")
        paths.append(path)
    return paths


def open_val(args: EvalSpec, variant: Variant) -> tuple[EnsembleCache, list[dict]]:
    """The primary's cache and the ensemble members' (checked against their bases and the
    shards), and the R bases' names and sha256s, the primary first."""
    expect = expected_provenance(args.base_ckpt, args.shards, args.split, variant)
    root = args.ensemble_cache or args.cache / "ens"
    ckpts = [args.base_ckpt, *args.ensemble_base_ckpts]
    members = [{"name": member_name(c), "base_sha256": sha256_file(c)} for c in ckpts]
    cache = open_ensemble(cache_path(args.cache, variant, args.split), expect,
                          [cache_path(member_cache_root(root, c), variant, args.split)
                           for c in args.ensemble_base_ckpts],
                          [m["base_sha256"] for m in members[1:]])
    return cache, members if args.ensemble_base_ckpts else []


def check_base(path: Path, variant: Variant) -> BaseCard:
    """The base (QCNet or mmTrans), refused unless it fits ``variant`` (before any forward)."""
    return base_card(path, variant)


def world_seed(av2_root: Path | None) -> int | None:
    """The seed of a synthetic world (its ``synth.json``); None for real data."""
    record = None if av2_root is None else av2_root / "synth.json"
    return json.loads(record.read_text())["seed"] if record and record.is_file() else None


def selection(args: EvalSpec, decoders: dict[str, Learned], seed: int | None) -> dict:
    """Which split chose each checkpoint and which one is scored, each named by what it is:
    ``{"split", "shard_fingerprint", "world_seed"}``, the scored world's ``seed`` when those
    shards are among ``args.shards``'. The base's comes from the ``metrics.json``
    train-base writes beside it (None for a base trained elsewhere)."""
    here = {p.parent.name: load_manifest(p.parent)["fingerprint"]
            for p in args.shards.glob("*/manifest.json")}

    def named(split: str | None, fingerprint: str | None) -> dict | None:
        if split is None:
            return None
        return {"split": split, "shard_fingerprint": fingerprint,
                "world_seed": seed if fingerprint in here.values() else None}

    metrics = args.base_ckpt.parent / "metrics.json"
    base = json.loads(metrics.read_text()) if metrics.is_file() else None
    return {"scored": named(args.split, here[args.split]),
            "base": None if base is None else named(base.get("select_split", "val"),
                                                    base.get("select_shard_fingerprint")),
            "decoders": {name: named(d.select_split, d.select_shards)
                         for name, d in decoders.items()}}


def previous_consistency(args: EvalSpec, variant: Variant,
                         decoders: dict[str, Learned], arrays: dict, device: str
                         ) -> dict[str, float]:
    """Each row's consistency between t-1 and t (``diagnostics.consistency_across``): the
    decoders run again on the lagged cache, over the scenario steps the latest frame's rows
    cover. The single-frame row is included (it equals the one from the cache's own frames)."""
    lagged = variant.lagged(1)
    expect = expected_provenance(args.base_ckpt, args.shards, args.split, lagged)
    cache = QueryCache(cache_path(args.previous_cache, lagged, args.split), expect)
    indices = focal_indices(cache, args.batch_size)
    # The lagged frame predicts from one step earlier: its first evaluated step is not one
    # the latest frame predicts, so every row reads one step later in its own F steps.
    horizon = variant.horizon_slice(lagged.latest_step)
    kept_horizons = {name: d.decoder.horizon for name, d in decoders.items()}
    try:
        for learned in decoders.values():
            learned.decoder.horizon = horizon
        back = collect(cache, indices, decoders, args.batch_size, device)
    finally:
        for name, learned in decoders.items():
            learned.decoder.horizon = kept_horizons[name]
    row_of = {key: i for i, key in enumerate(zip(back["scenario_id"], back["track_id"],
                                                 strict=True))}
    keys = list(zip(arrays["scenario_id"], arrays["track_id"], strict=True))
    missing = [k for k in keys if k not in row_of]
    if missing:
        raise EvaluationError(f"{cache.path}: no sample for {len(missing)} of the "
                              f"{len(keys)} focal agents (first: {missing[0]})")
    rows = np.array([row_of[k] for k in keys])
    first = horizon.start - lagged.horizon_slice(lagged.latest_step).start
    steps = slice(first, first + variant.eval_steps)  # of the lagged cache's own horizon
    frames = ((back["origin"][rows], back["heading"][rows]), (arrays["origin"], arrays["heading"]))
    keep = kept_agents(arrays["gt_mask"])
    out = {BASELINE: consistency_across(
        (arrays["traj"][:, -1], arrays["pi"][:, -1]),
        (back["traj"][rows, -1][:, :, steps], back["pi"][rows, -1]), frames, keep)}
    for name in decoders:
        out[name] = consistency_across((arrays[f"{name}/traj"], arrays[f"{name}/pi"]),
                                       (back[f"{name}/traj"][rows], back[f"{name}/pi"][rows]),
                                       frames, keep)
    return out


def run(args: argparse.Namespace) -> int:
    evaluate_split(spec_from_args(EvalSpec, args))
    return 0


def evaluate_split(args: EvalSpec) -> Path:
    """Score every method, write ``<out>/<name>.{md,json}`` and the figures; -> the JSON."""
    started = time.perf_counter()
    variant = get_variant(args.variant)
    base = check_base(args.base_ckpt, variant)
    cache, members = open_val(args, variant)
    if not cache.primary.has_gt:
        raise EvaluationError(f"{cache.primary.path}: the {args.split} split has no ground "
                              "truth")
    base_sha256 = sha256_file(args.base_ckpt)
    decoders = load_decoders(args.agg_ckpts, base_sha256, variant,
                             [m["base_sha256"] for m in members[1:]], base, args.cache)
    indices = focal_indices(cache.primary, args.batch_size)
    device = args.device
    arrays = collect(cache, indices, decoders, args.batch_size, device)
    seed = world_seed(args.av2_root)
    synthetic = seed is not None
    dataset = DatasetInfo(args.split, len(indices), synthetic,
                          source=str(args.av2_root or args.shards))
    learned = {name: (arrays[f"{name}/traj"], arrays[f"{name}/pi"]) for name in decoders}
    ensemble = (arrays["members/traj"], arrays["members/pi"]) if members else None
    evaluation = evaluate(variant, arrays["traj"], arrays["pi"], arrays["gt"],
                          arrays["gt_mask"], learned, arrays["scenario_id"], dataset,
                          ensemble=ensemble, ensemble_members=members,
                          n_resamples=args.n_resamples)
    prefix = args.name or variant.name
    figures = []
    if decoders:
        method = "learned_add" if "learned_add" in decoders else next(iter(decoders))
        figures = draw_cases(args.out, arrays, evaluation, ShardStore(args.shards, args.split),
                             variant, method, args.num_figures, prefix)
    means = {name: row["means"] for name, row in evaluation.report["methods"].items()}
    figures.append(plot_metric_bars(means, args.out / "figures" / f"{prefix}-bars.png"))
    diagnostics = diagnose(variant, arrays, {n: d.decoder for n, d in decoders.items()})
    if args.previous_cache is not None:
        diagnostics["consistency_m"]["across_caches"] = previous_consistency(
            args, variant, decoders, arrays, device)
    figures.append(plot_per_frame(diagnostics, args.out / "figures" / f"{prefix}-frames.png"))
    report = {**evaluation.report, "figures": [str(f) for f in figures],
              "base": {"path": shown_path(args.base_ckpt), "sha256": base_sha256},
              "selection": selection(args, decoders, seed),
              "diagnostics": diagnostics}
    md, js = write_report(report, args.out, args.name)
    print(to_markdown(report, link_base=args.out))
    print(f"eval-val: {variant.name}/{args.split}: {len(indices)} focal agents, "
          f"{len(means)} methods in {time.perf_counter() - started:.0f} s -> {md}, {js}")
    return js

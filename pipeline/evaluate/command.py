"""``tempens eval-val``: every method on the val split's focal agents, and the report.

Reads the val query cache (checked against the base checkpoint and the shards), runs each
trained aggregation decoder on it (no base forward: the cache holds what they read), scores
the single-frame baseline, the trajectory-level aggregations and the learned rows with av2's
metrics, and writes ``<out>/<variant>-val.{md,json}`` and figures under ``<out>/figures/``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model.aggregation.checkpoint import load_aggregation
from model.checkpoint import sha256_file
from pipeline.cache.reader import QueryCache, expected_provenance
from pipeline.cache.store import cache_path
from pipeline.config import Variant, get_variant
from pipeline.evaluate.errors import EvaluationError
from pipeline.evaluate.figures import plot_case, plot_metric_bars, select_cases
from pipeline.evaluate.report import BASELINE, DatasetInfo, evaluate, to_markdown, write_report
from pipeline.evaluate.submission import agent_to_world
from pipeline.shards.reader import ShardStore

FOCAL = 3  # AV2 TrackCategory.FOCAL_TRACK: the benchmark scores focal agents only


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--variant", default="50_60", help="50_60 or 40_70")
    parser.add_argument("--split", default="val", help="a split with ground truth")
    parser.add_argument("--cache", type=Path, default=Path("data/cache"))
    parser.add_argument("--shards", type=Path, default=Path("data/shards"))
    parser.add_argument("--base-ckpt", type=Path, required=True,
                        help="the base checkpoint the cache was built with")
    parser.add_argument("--agg-ckpts", type=Path, nargs="*", default=[],
                        help="trained aggregation decoders (agg.ckpt), one row each")
    parser.add_argument("--av2-root", type=Path, default=None,
                        help="the AV2 folder the shards came from (labels the report)")
    parser.add_argument("--out", type=Path, default=Path("reports"))
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--num-figures", type=int, default=4)
    parser.add_argument("--n-resamples", type=int, default=2000)


def focal_indices(cache: QueryCache, batch_size: int) -> np.ndarray:
    """Global sample indices of the cache's focal agents, in store order."""
    found = []
    for start in range(0, len(cache), batch_size):
        idx = np.arange(start, min(start + batch_size, len(cache)))
        found.append(idx[cache.read(idx).category.numpy() == FOCAL])
    return np.concatenate(found) if found else np.zeros(0, dtype=np.int64)


@torch.inference_mode()
def collect(cache: QueryCache, indices: np.ndarray, decoders: dict, batch_size: int) -> dict:
    """Arrays over the focal samples: candidates, ground truth, frames, learned outputs."""
    parts: dict[str, list] = {}
    for start in tqdm(range(0, len(indices), batch_size), desc="eval-val", unit="batch"):
        batch = cache.read(indices[start:start + batch_size])
        arrays = {"traj": batch.traj, "pi": batch.pi, "gt": batch.gt, "gt_mask": batch.gt_mask,
                  "origin": batch.inputs.pos_hist[:, -1], "heading": batch.inputs.head_hist[:, -1]}
        for name, decoder in decoders.items():
            out = decoder(batch)
            arrays[f"{name}/traj"], arrays[f"{name}/pi"] = out["loc_refine"], out["pi"]
        for key, value in arrays.items():
            if value is not None:  # no ground truth on the test split
                parts.setdefault(key, []).append(value.numpy())
        parts.setdefault("scenario_id", []).extend(batch.scenario_id)
        parts.setdefault("track_id", []).extend(batch.track_id)
    return {k: v if k in ("scenario_id", "track_id") else np.concatenate(v)
            for k, v in parts.items()}


def load_decoders(paths: list[Path], base_sha: str, variant: Variant) -> dict:
    """``learned_<agg>`` -> decoder; refuses decoders trained on another base or variant."""
    decoders = {}
    for path in paths:
        decoder, hparams = load_aggregation(path, expect_base_sha=base_sha)
        if hparams["variant"] != variant.name:
            raise EvaluationError(f"{path}: trained for variant {hparams['variant']}, "
                                  f"not {variant.name}")
        decoders[f"learned_{hparams['agg']}"] = decoder
    return decoders


def draw_cases(out: Path, arrays: dict, evaluation, store: ShardStore, variant: Variant,
               method: str, n: int) -> list[Path]:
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
        path = out / "figures" / f"{variant.name}-case-{sid[:8]}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        plot_case(path, lanes[2::3], history, gt, world(arrays["traj"][i, -1]),
                  world(arrays[f"{method}/traj"][i]), world(arrays["traj"][i].reshape(
                      -1, *arrays["traj"].shape[-2:])), title=f"{sid} ({method})")
        paths.append(path)
    return paths


def run(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    variant = get_variant(args.variant)
    expect = expected_provenance(args.base_ckpt, args.shards, args.split, variant)
    cache = QueryCache(cache_path(args.cache, variant, args.split), expect)
    if not cache.has_gt:
        raise EvaluationError(f"{cache.path}: the {args.split} split has no ground truth")
    decoders = load_decoders(args.agg_ckpts, sha256_file(args.base_ckpt), variant)
    indices = focal_indices(cache, args.batch_size)
    arrays = collect(cache, indices, decoders, args.batch_size)
    synthetic = args.av2_root is not None and (args.av2_root / "synth.json").is_file()
    dataset = DatasetInfo(args.split, len(indices), synthetic,
                          source=str(args.av2_root or args.shards))
    learned = {name: (arrays[f"{name}/traj"], arrays[f"{name}/pi"]) for name in decoders}
    evaluation = evaluate(variant, arrays["traj"], arrays["pi"], arrays["gt"],
                          arrays["gt_mask"], learned, arrays["scenario_id"], dataset,
                          n_resamples=args.n_resamples)
    figures = []
    if decoders:
        method = "learned_add" if "learned_add" in decoders else next(iter(decoders))
        figures = draw_cases(args.out, arrays, evaluation, ShardStore(args.shards, args.split),
                             variant, method, args.num_figures)
    means = {name: row["means"] for name, row in evaluation.report["methods"].items()}
    figures.append(plot_metric_bars(means, args.out / "figures" / f"{variant.name}-bars.png"))
    report = {**evaluation.report, "figures": [str(f) for f in figures]}
    md, js = write_report(report, args.out)
    print(to_markdown(report, link_base=args.out))
    print(f"eval-val: {variant.name}/{args.split}: {len(indices)} focal agents, "
          f"{len(means)} methods in {time.perf_counter() - started:.0f} s -> {md}, {js}")
    return 0

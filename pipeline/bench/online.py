"""``tempens bench-online``: per-frame latency of single-frame vs temporally ensembled prediction.

Three settings per scene (the paper's Table 5 compares the first two, on a GPU: 80 ms and
108 ms, a ratio of 1.35):

- ``single_full``: the single-frame base, every frame re-encoding the map and the T-step window;
- ``te_full``: temporal ensembling (the base, then the aggregation decoder over the last M
  frames' mode queries) on the same full recomputation;
- ``te_incremental``: temporal ensembling with incremental encoding (only the newest step).

Each setting streams a scene's frames (the three in lockstep, see ``run_streams``): the T-1
steps before the first full window are only observed (``OnlinePredictor.observe``, no
decoder), prediction starts at the first full window (step T-1), the first ``--warmup``
predicted frames are untimed and the next ``--frames`` timed. Every predicted frame predicts
every track in it. The ensemble of a timed frame holds the queries of the frames predicted
so far (the aggregation's cost does not depend on how many of its M frames are valid).
Scenes: one built to the paper's densest counts (190 agents, 169 polygons) and the real AV2
fixtures.

``incremental_vs_full`` compares the two TE settings' predictions frame by frame. They agree
at the first full window; later, the full window's first-step rule (its first step is never
valid, so the oldest steps lack temporal context) reaches the decoder whenever the receptive
field (``num_agent_layers * time_span + num_t2m_steps`` steps) spans the whole window, as in
the ``full`` configuration (2 x 10 + 30 = 50). The section gives the displacement between
the two predictions and, on the fixtures, the change of minADE/minFDE (focal and scored
tracks fully observed over the horizon).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from av2.datasets.motion_forecasting.data_schema import TrackCategory

from model.aggregation.checkpoint import init_from_base
from model.aggregation.decoder import AggregationDecoder
from model.errors import InputError
from model.metrics import displacement_metrics
from model.online.predictor import Encoding, Frame, OnlinePredictor, Prediction
from model.qcnet.checkpoint import load_base
from model.qcnet.config import QCNetConfig
from model.qcnet.network import QCNet
from model.variant import Variant, get_variant
from pipeline.bench.harness import (
    AV2_VAL,
    PARITY_CKPT,
    Host,
    Timings,
    add_out,
    check_counts,
    load_average,
    print_summary,
    timed,
    write_result,
)
from pipeline.online.scenes import record_frames, synthetic_drive, synthetic_map
from pipeline.options import add_base_ckpt, add_device, add_variant
from pipeline.shards.scenario import ScenarioRecord, load_scenario

PAPER_SINGLE_MS = 80.0
PAPER_TE_MS = 108.0
PAPER_RATIO = 1.35  # 108 ms / 80 ms, rounded as the paper's text does
FIXTURES = AV2_VAL
SETTINGS: tuple[tuple[str, bool, Encoding], ...] = (
    ("single_full", False, "full"), ("te_full", True, "full"),
    ("te_incremental", True, "incremental"))
_SCORED = (TrackCategory.SCORED_TRACK.value, TrackCategory.FOCAL_TRACK.value)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_variant(parser)
    parser.add_argument("--size", default="full", choices=("full", "small"),
                        help="base configuration; full uses the parity checkpoint's random "
                             "weights when the variant is 50_60")
    add_base_ckpt(parser, required=False,
                  help="a trained base to time instead of random weights (must fit "
                       "--variant; --size is then the checkpoint's)")
    parser.add_argument("--frames", type=int, default=5, help="timed frames per setting")
    parser.add_argument("--warmup", type=int, default=1, help="untimed predicted frames first")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    add_device(parser)
    parser.add_argument("--scenarios", type=Path, nargs="*", default=None,
                        help="AV2 scenario folders (default: the real fixtures)")
    parser.add_argument("--dense-agents", type=int, default=190)
    parser.add_argument("--dense-polygons", type=int, default=169)
    add_out(parser, "online")


@dataclass
class Scene:
    """One benchmark stream: its map, its frames (steps 0..last) and, if real, its record."""

    name: str
    map_features: dict[str, np.ndarray]
    frames: list[Frame]
    record: ScenarioRecord | None


def build_models(variant: Variant, size: str, base_ckpt: Path | None = None
                 ) -> tuple[QCNet, AggregationDecoder, str]:
    """The frozen base and an ``add`` aggregator started from its decoder -> (.., weights).

    ``base_ckpt``'s weights, refused unless it fits ``variant``; without it random weights,
    the parity checkpoint's for ``full`` 50/60, else seed 0.
    """
    expected = QCNetConfig.for_variant(variant, size)
    if base_ckpt is not None:
        base, weights = load_base(base_ckpt, variant=variant), str(base_ckpt)
    # The parity checkpoint is the reference's 50/60 configuration.
    elif size == "full" and variant.name == "50_60" and PARITY_CKPT.exists():
        base, weights = load_base(PARITY_CKPT, expected=expected), str(PARITY_CKPT)
    else:
        torch.manual_seed(0)
        base, weights = QCNet(expected).eval(), "random init, seed 0"
    agg = AggregationDecoder(base.config, "add", variant.horizon_slice(variant.latest_step))
    init_from_base(agg, base.decoder.state_dict())
    return base, agg.eval(), weights


def make_predictors(base: QCNet, agg: AggregationDecoder, variant: Variant,
                    map_features: dict[str, np.ndarray], device: torch.device | str
                    ) -> dict[str, OnlinePredictor]:
    """One predictor per setting of ``SETTINGS`` on ``device``, the map set."""
    predictors = {}
    for setting, ensemble, encoding in SETTINGS:
        predictors[setting] = OnlinePredictor(base, agg if ensemble else None,
                                              variant.num_frames, encoding, device=device)
        predictors[setting].set_map(map_features)
    return predictors


def run_streams(predictors: dict[str, OnlinePredictor], frames: Sequence[Frame], first: int,
                warmup: int) -> tuple[dict[str, list[float]], dict[str, dict[int, Prediction]]]:
    """Observe the frames before ``first``, predict the rest -> (timed seconds, predictions).

    The predictors advance in lockstep, frame by frame, in an order rotating per frame:
    on a shared machine a load burst then hits every setting alike instead of whichever
    happened to run during it. Frames from ``first + warmup`` on are timed; predictions are
    kept per setting and step.
    """
    names = list(predictors)
    times: dict[str, list[float]] = {name: [] for name in names}
    preds: dict[str, dict[int, Prediction]] = {name: {} for name in names}
    for index, frame in enumerate(frames):
        if frame.step < first:
            for predictor in predictors.values():
                predictor.observe(frame)
            continue
        shift = index % len(names)
        for name in names[shift:] + names[:shift]:
            preds[name][frame.step], elapsed = timed(partial(predictors[name].step, frame))
            if frame.step >= first + warmup:
                times[name].append(elapsed)
    return times, preds


def _displacement(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    """Per-point distances [B * K * S] between world trajectories [B, K, S, 2]."""
    return torch.linalg.vector_norm(a - b, dim=-1).reshape(-1).numpy()


def _summary(diff: np.ndarray) -> dict[str, float]:
    """Signed mean (the direction of the change), mean and max of |diff|."""
    if not len(diff):
        return {}
    return {"mean": float(diff.mean()), "mean_abs": float(np.abs(diff).mean()),
            "max_abs": float(np.abs(diff).max())}


def compare(inc: dict[int, Prediction], full: dict[int, Prediction], first: int,
            horizon: slice, record: ScenarioRecord | None) -> dict[str, Any]:
    """Incremental vs full-recomputation predictions of the same frames (module docstring).

    ``first`` is the first full window, where the two must agree; ``horizon`` the ensemble's
    slice of the F steps, over which the metrics of both the ensemble and the single-frame
    prediction are taken.
    """
    out: dict[str, Any] = {}
    metrics: dict[str, dict[str, list[float]]] = {}
    row_of = {str(t): i for i, t in enumerate(record.track_id)} if record is not None else {}
    for kind, traj_of, prob_of in (("ensemble", "traj", "prob"),
                                   ("single", "single_traj", "single_prob")):
        disp, prob_diff, first_max = [], [], 0.0
        per_step_max = {}
        for step in sorted(inc):
            a, b = inc[step], full[step]
            if a.track_id != b.track_id:
                raise RuntimeError(f"step {step}: the two settings predicted different tracks")
            d = _displacement(getattr(a, traj_of), getattr(b, traj_of))
            step_max = float(d.max()) if len(d) else 0.0
            if step == first:
                first_max = step_max
                continue
            disp.append(d)
            per_step_max[step] = step_max
            prob_diff.append(float((getattr(a, prob_of) - getattr(b, prob_of)).abs().max()))
            if record is not None:
                for setting, pred in (("incremental", a), ("full", b)):
                    for name, values in _metrics(pred, traj_of, prob_of, step, horizon,
                                                 record, row_of).items():
                        metrics.setdefault(kind, {}).setdefault(f"{name}_{setting}", []).extend(
                            values)
        flat = np.concatenate(disp) if disp else np.zeros(0)
        entry: dict[str, Any] = {
            "first_window_max_displacement_m": first_max,
            "later_frames": len(disp),
            "displacement_mean_m": float(flat.mean()) if len(flat) else None,
            "displacement_max_m": float(flat.max()) if len(flat) else None,
            "max_displacement_per_step_m": per_step_max,
            "prob_max_abs_diff": max(prob_diff) if prob_diff else None,
        }
        if kind in metrics:
            m = metrics[kind]
            entry["samples"] = len(m["minADE_full"])
            for name in ("minADE", "minFDE"):
                inc_v, full_v = np.asarray(m[f"{name}_incremental"]), np.asarray(m[f"{name}_full"])
                entry[f"{name}_incremental"] = float(inc_v.mean())
                entry[f"{name}_full"] = float(full_v.mean())
                entry[f"{name}_diff"] = _summary(inc_v - full_v)  # incremental - full
        out[kind] = entry
    return out


def _metrics(pred: Prediction, traj_of: str, prob_of: str, step: int, horizon: slice,
             record: ScenarioRecord, row_of: dict[str, int]) -> dict[str, list[float]]:
    """minADE/minFDE of the scored tracks fully observed over the horizon after ``step``."""
    traj = getattr(pred, traj_of)
    if traj_of == "single_traj":
        traj = traj[:, :, horizon]
    steps = traj.shape[2]
    future = np.arange(step + 1, step + 1 + steps)
    if future[-1] >= record.num_steps:
        return {}
    picked, rows = [], []
    for b, track in enumerate(pred.track_id):
        row = row_of[track]
        if record.track_category[row] in _SCORED and record.observed[row, future].all():
            picked.append(b)
            rows.append(row)
    if not picked:
        return {}
    target = torch.from_numpy(record.position[rows][:, future]).double()
    sel = torch.tensor(picked)
    result = displacement_metrics(traj[sel], getattr(pred, prob_of)[sel].clamp_min(1e-12).log(),
                                  target, torch.ones(target.shape[:2], dtype=torch.bool))
    return {name: result[name].tolist() for name in ("minADE", "minFDE")}


def load_scenes(args: argparse.Namespace, last: int) -> list[Scene]:
    """The dense synthetic scene and the real scenarios, frames of steps 0..``last``."""
    rng = np.random.default_rng(0)
    scenes = [Scene(f"dense_{args.dense_agents}x{args.dense_polygons}",
                    synthetic_map(rng, args.dense_polygons),
                    list(synthetic_drive(rng, args.dense_agents, last + 1)), None)]
    paths = args.scenarios if args.scenarios is not None else (
        sorted(p for p in FIXTURES.iterdir() if p.is_dir()) if FIXTURES.is_dir() else [])
    for path in paths:
        record = load_scenario(path)
        if last >= record.num_steps:
            raise InputError(f"{path} has {record.num_steps} steps; "
                             f"--warmup + --frames need step {last}")
        scenes.append(Scene(path.name, record.map_features,
                            list(record_frames(record, last=last)), record))
    return scenes


def _ms(times: list[float]) -> tuple[float, float]:
    """Median and p90 of per-frame seconds, in milliseconds."""
    timings = Timings(tuple(times))
    return 1e3 * timings.median, 1e3 * timings.percentile(90)


@torch.no_grad()
def run(args: argparse.Namespace) -> int:
    check_counts(args.frames, args.warmup, names=("--frames", "--warmup"))
    torch.set_num_threads(args.threads)
    load_start = load_average()
    variant = get_variant(args.variant)
    base, agg, weights = build_models(variant, args.size, args.base_ckpt)
    first = variant.num_historical_steps - 1  # the first full window
    scenes = load_scenes(args, first + args.warmup + args.frames - 1)
    report: dict[str, dict[str, Any]] = {}
    comparison: dict[str, dict[str, Any]] = {}
    for scene in scenes:
        row: dict[str, Any] = {
            "agents_max": max(len(f.track_id) for f in scene.frames[first:]),
            "polygons": int(len(scene.map_features["map_polygon__position"])),
        }
        predictors = make_predictors(base, agg, variant, scene.map_features, args.device)
        times, preds = run_streams(predictors, scene.frames, first, args.warmup)
        for setting, _, _ in SETTINGS:
            row[f"{setting}_median_ms"], row[f"{setting}_p90_ms"] = _ms(times[setting])
        single = row["single_full_median_ms"]
        row["ratio_te_full"] = row["te_full_median_ms"] / single  # b / a
        row["ratio_te_incremental"] = row["te_incremental_median_ms"] / single  # c / a
        row["paper_ratio"] = PAPER_RATIO
        row["te_incremental_within_single"] = row["te_incremental_median_ms"] <= single
        report[scene.name] = row
        comparison[scene.name] = compare(preds["te_incremental"], preds["te_full"], first,
                                         agg.horizon, scene.record)
        ens = comparison[scene.name]["ensemble"]
        print(f"{scene.name}: {row['agents_max']} agents, {row['polygons']} polygons | "
              f"single {single:.0f} ms, TE full {row['te_full_median_ms']:.0f} ms "
              f"(x{row['ratio_te_full']:.2f}), TE incremental "
              f"{row['te_incremental_median_ms']:.0f} ms (x{row['ratio_te_incremental']:.2f}); "
              f"paper x{PAPER_RATIO} | incremental vs full: max "
              f"{ens['displacement_max_m'] or 0.0:.3g} m", flush=True)
    write_result(args.out, {
        "variant": variant.name, "size": args.size, "weights": weights,
        "threads": args.threads, "device": args.device, "frames": args.frames,
        "warmup": args.warmup,
        "first_predicted_step": first, "machine": Host.capture().cpu,
        "load_average_start": load_start, "load_average_end": load_average(),
        "paper": {"single_ms": PAPER_SINGLE_MS, "te_ms": PAPER_TE_MS, "ratio": PAPER_RATIO},
        "receptive_field_steps": base.config.num_agent_layers * base.config.span
        + base.config.t2m_steps,
        "scenes": report, "incremental_vs_full": comparison,
    })
    print_summary("bench-online", args.out)
    return 0

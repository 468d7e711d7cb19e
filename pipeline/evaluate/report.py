"""The validation report: our numbers laid out like the paper's tables, paired differences,
miss counts, and the paper's own figures beside ours (always labelled as the paper's).

:func:`evaluate` is the whole evaluation from arrays: baseline, the four trajectory-level
aggregations, the learned rows and, given a model ensemble, its rows (the paper's Table VII),
scored and compared. :func:`write_report` writes the Markdown and JSON files.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from model.metrics import COLLAPSE_MAX_FDE_RATIO, COLLAPSE_MIN_EFFECTIVE_MODES_SHARE
from model.variant import Variant
from pipeline.evaluate.av1_metrics import av1_agent_metrics
from pipeline.evaluate.baselines import BASELINES, softmax
from pipeline.evaluate.bootstrap import (
    LEVEL,
    N_RESAMPLES,
    SEED,
    miss_counts,
    paired_differences,
)
from pipeline.evaluate.errors import EvaluationError, check_finite, check_shape
from pipeline.evaluate.metrics import (
    METRICS,
    MISS_THRESHOLD_M,
    AgentMetrics,
    agent_metrics,
    kept_agents,
    summarise,
)

#: Row-name prefixes of the model-ensemble rows (R bases, the latest frame) and the dual ones.
MODEL_ENS = "model_ens_"
DUAL_ENS = "dual_ens_"
#: ``latest``: the control, the decoder recipe fed only the latest frame's queries.
LATEST_ONLY = "latest_only_"
_LEARNED_PREFIX = {"temporal": "", "model": MODEL_ENS, "dual": DUAL_ENS, "latest": LATEST_ONLY}


ZERO_INIT = "_zero_init"


def learned_row(input: str, agg: str, init: str = "standard") -> str:
    """The row of a decoder trained with aggregation ``agg`` on ``input`` (temporal, model,
    dual or latest; see ``pipeline.ensemble.cache``), e.g. ``learned_add``,
    ``dual_ens_learned_add``; a ``cross_attn`` decoder trained from the zero init (``init``)
    gets its own row, ``learned_cross_attn_zero_init``."""
    suffix = ZERO_INIT if agg == "cross_attn" and init == "zero" else ""
    return f"{_LEARNED_PREFIX[input]}learned_{agg}{suffix}"


#: Row names. Learned rows are named by the caller; these have fixed meanings.
BASELINE = "single_frame"
LEARNED_ADD = learned_row("temporal", "add")
LEARNED_CROSS_ATTN = learned_row("temporal", "cross_attn")
LEARNED_MEAN = learned_row("temporal", "mean")
TRAJECTORY_METHODS: tuple[str, ...] = tuple(BASELINES)
#: Trajectory-level model ensembling: the R bases' latest-frame modes pooled, then K-means
#: (QCNet's ensembling); the paper describes its K-means as confidence-weighted.
ENSEMBLE_TRAJECTORY_METHODS: tuple[str, ...] = ("kmeans", "weighted_kmeans")

METRIC_LABELS = {"minADE6": "minADE6", "minFDE6": "minFDE6", "MR6": "MR6",
                 "brier_minFDE6": "b-minFDE6", "minADE1": "minADE1", "minFDE1": "minFDE1"}
_OPERATIONS = {"add": "element-wise add", "cross_attn": "cross-attention",
               "mean": "mean, ablation"}
_INPUT_LABELS = {"temporal": "TempEns", "model": "ModelEns", "dual": "ModelEns & TempEns"}
METHOD_LABELS = {BASELINE: "Single frame (latest frame's 6 modes)",
                 "top_k": "TempEns w/ Top-K", "nms": "TempEns w/ NMS",
                 "kmeans": "TempEns w/ K-means", "weighted_kmeans": "TempEns w/ weighted K-means",
                 MODEL_ENS + "kmeans": "ModelEns w/ TrajAgg (K-means)",
                 MODEL_ENS + "weighted_kmeans": "ModelEns w/ TrajAgg (weighted K-means)",
                 **{learned_row(i, a): f"{text} w/ LearnAgg ({op})"
                    for i, text in _INPUT_LABELS.items() for a, op in _OPERATIONS.items()},
                 **{learned_row("latest", a): "Control: the same decoder recipe on the latest "
                    f"frame alone ({op})" for a, op in _OPERATIONS.items()},
                 **{learned_row(i, "cross_attn", "zero"): f"{text} w/ LearnAgg (cross-attention, "
                    "zero-initialised gains)" for i, text in _INPUT_LABELS.items()}}

# The paper's own figures, copied from its tables as data: K.-Y. Hong, C.-C. Wang, W.-C. Lin,
# "Multi-modal Motion Prediction using Temporal Ensembling with Learning-based Aggregation"
# (/work/shared/seed/temporal-ensembling-paper.tex), Tables I-V and VII in order of appearance.
# Each row is (minADE, minFDE, MissRate) with MissRate as a fraction; `ours` names the row of
# ours that corresponds, if any.
PAPER_TABLES: dict[str, dict[str, Any]] = {
    "I": {"label": "tab:issue-of-different-aggregation",
          "title": "Temporal ensembling with trajectory-level aggregation",
          "setting": "QCNet 50/60, AV2 validation set, evaluated on [10, 60)",
          "rows": [("QCNet", (0.50, 0.99, 0.1073), BASELINE),
                   ("QCNet + TempEns w/ Top-K", (0.72, 1.65, 0.2480), "top_k"),
                   ("QCNet + TempEns w/ NMS", (0.64, 1.19, 0.1227), "nms"),
                   # The paper's K-means averages members weighted by confidence.
                   ("QCNet + TempEns w/ K-means", (0.51, 1.01, 0.1072), "weighted_kmeans")]},
    "II": {"label": "tab:comparison-with-different-fusion",
           "title": "The two operations of learning-based aggregation",
           "setting": "QCNet 50/60, AV2 validation set, evaluated on [10, 60)",
           "rows": [("LearnAgg w/ CrossAttn", (0.48, 0.95, 0.0972), LEARNED_CROSS_ATTN),
                    ("LearnAgg w/ ElementWiseAdd", (0.48, 0.94, 0.0957), LEARNED_ADD)]},
    "III": {"label": "tab:comparison-with-different-aggregation",
            "title": "Quantitative results I (main comparison)",
            "setting": "QCNet 50/60, AV2 validation set, evaluated on [10, 60)",
            "rows": [("QCNet", (0.50, 0.99, 0.1073), BASELINE),
                     ("TempEns w/ LearnAgg + QCNet", (0.48, 0.94, 0.0957), LEARNED_ADD)]},
    "IV": {"label": "tab:comparison-with-5060",
           "title": "Base model configurations",
           "setting": "QCNet 50/60 vs 40/70, evaluated on [0, 60); split not stated",
           "rows": [("QCNet - Naive (50/60)", (0.65, 1.27, 0.16), None),
                    ("QCNet - (40/70)", (0.68, 1.32, 0.17), BASELINE)]},
    "V": {"label": "tab:comparison-with-sota",
          "title": "Quantitative results II (AV2 test set)",
          "setting": "AV2 test set, evaluated on [0, 60); * = the 40/70 base model",
          "rows": [("GANet", (0.69, 1.33, 0.18), None),
                   ("ProphNet", (0.65, 1.31, 0.17), None),
                   ("QCNet*", (0.68, 1.32, 0.17), BASELINE),
                   ("TempEns w/ LearnAgg + QCNet*", (0.65, 1.27, 0.16), LEARNED_ADD)]},
    "VII": {"label": "tab:both-ensembling-v2",
            "title": "Model and temporal ensembling",
            "setting": "QCNet 50/60, AV2 validation set, evaluated on [10, 60)",
            "rows": [("Baseline", (0.50, 0.99, 0.1073), BASELINE),
                     # QCNet's confidence-weighted K-means, as in Table I.
                     ("+ ModelEns w/ TrajAgg", (0.50, 0.98, 0.1020),
                      MODEL_ENS + "weighted_kmeans"),
                     ("+ ModelEns w/ LearnAgg", (0.49, 0.96, 0.0984),
                      learned_row("model", "add")),
                     ("+ TempEns w/ LearnAgg", (0.48, 0.94, 0.0957), LEARNED_ADD),
                     ("+ ModelEns & TempEns w/ LearnAgg", (0.48, 0.94, 0.0952),
                      learned_row("dual", "add"))]},
    "VIII": {"label": "tab:comparison-with-mmTrans-v2",
             "title": "Ablation on alternative base models",
             "setting": "mmTrans 20/30, AV1 validation set, evaluated on [4, 30)",
             "rows": [("mmTrans", (0.62, 0.90, 0.0738), BASELINE),
                      ("TempEns w/ LearnAgg + mmTrans", (0.61, 0.88, 0.0682), LEARNED_ADD)]},
}
PAPER_METRICS = ("minADE", "minFDE", "MissRate")

#: Which paper table sits beside each of our tables, per variant. The paper reports 40/70
#: only in Tables IV and V (no 40/70 validation numbers for Tables I-III).
PAPER_BESIDE: dict[str, dict[str, str]] = {
    "50_60": {"trajectory_aggregation": "I", "learned_aggregation": "II", "main": "III",
              "ensembling": "VII"},
    "40_70": {"main": "IV"},
    "av1_20_30": {"main": "VIII"},
}
#: Shown at the end of the report unless one of our tables already has it beside it.
PAPER_CONTEXT: dict[str, tuple[str, ...]] = {"50_60": ("VII",), "40_70": ("V",)}

#: How each dataset's metrics are computed (the first of the conventions).
METRIC_SOURCES = {
    "av2": "Metrics use av2's own functions (compute_ade, compute_fde, "
           "compute_is_missed_prediction, compute_brier_fde) on the focal agent, over the "
           "evaluation interval only.",
    "av1": "Metrics follow argoverse-api's get_displacement_errors_and_miss_rate "
           "(pipeline.evaluate.av1_metrics, checked against it) on the AGENT, over the "
           "evaluation interval only, every step of it scored; minADE1 / minFDE1 are its "
           "metrics with one guess, the most probable.",
}
DATASET_LABELS = {"av2": "Argoverse 2", "av1": "Argoverse 1"}
#: Each dataset's per-agent metrics (the same ``METRICS``, its benchmark's definitions).
SCORERS = {"av2": agent_metrics, "av1": av1_agent_metrics}

CONVENTIONS = (
    "minFDE6: smallest final displacement over the 6 modes; minADE6 is the ADE of that same "
    "minFDE mode (AV2's and the reference's convention), not the smallest ADE over modes.",
    f"MR6: share of scenarios with minFDE6 > {MISS_THRESHOLD_M:g} m. brier-minFDE6: minFDE6 + "
    "(1 - p)^2 with p the minFDE mode's probability (probabilities renormalised to sum to 1).",
    "minADE1 / minFDE1: the most probable mode's ADE / FDE.",
    "Missing ground-truth steps: scored on valid steps only, the final step is the last valid "
    "one; agents with no valid step are dropped (the same agents for every method).",
    "Trajectory-level aggregation pools the M frames x 6 candidates with a per-frame softmax "
    "divided by M; K-means clusters endpoints (deterministic greedy k-means++ seeding, then "
    "Lloyd); NMS suppresses endpoints within 2.5 m and fills up with the best suppressed ones.",
    "Paired differences are method - baseline per scenario, averaged; intervals are bootstrap "
    "percentile intervals over scenarios, one fixed set of resamples for every row.",
    "Model ensembling (rows model_ens_*, dual_ens_*): R bases cached on the same samples. "
    "Trajectory level: the R x 6 latest-frame modes pooled (per-model softmax divided by R), "
    "then K-means. Learned: one decoder on the primary base's scene encoding, initialised "
    "from its decoder, fed the mode queries averaged over the R bases (model: the latest "
    "frame only; dual: every frame, then temporal ensembling over the M frames).",
)


@dataclass(frozen=True)
class DatasetInfo:
    """What was evaluated, as the caller knows it."""

    split: str
    num_scenarios: int
    synthetic: bool
    source: str = ""  # e.g. the root folder or the synthetic world's seed
    notes: str = ""


@dataclass(frozen=True)
class Evaluation:
    """:func:`evaluate`'s result: the report and the per-scenario metrics behind it.

    ``rows[method][metric]`` are arrays over the kept scenarios, which are ``scenario_ids``;
    ``kept [S]`` marks them among the inputs (so callers can index their own arrays).
    """

    report: dict[str, Any]
    rows: dict[str, AgentMetrics]
    scenario_ids: list[str]
    kept: NDArray[np.bool_] = field(repr=False)


def evaluate(variant: Variant, candidates: NDArray, logits: NDArray, gt: NDArray | None,
             gt_mask: NDArray | None, learned: Mapping[str, tuple[NDArray, NDArray]],
             scenario_ids: Sequence[str], dataset: DatasetInfo, *,
             ensemble: tuple[NDArray, NDArray] | None = None,
             ensemble_members: Sequence[Mapping[str, str]] = (),
             n_resamples: int = N_RESAMPLES, seed: int = SEED, chunk: int = 2048,
             figures: Sequence[str | Path] = ()) -> Evaluation:
    """Score the baseline, the trajectory-level aggregations and the learned rows.

    ``candidates [S, M, K, H, 2]`` and ``logits [S, M, K]`` are the base's predictions at the
    M frames (oldest first) in the latest frame's agent frame; ``gt [S, H, 2]`` in the same
    frame with ``gt_mask [S, H]`` (None: all valid); ``learned[name] = (traj [S, K, H, 2],
    logits [S, K])``, model-ensemble rows named by ``learned_row``. ``ensemble`` is the R
    bases' latest-frame modes ``(traj [S, R, K, H, 2], logits [S, R, K])``, the primary first,
    for the trajectory-level model-ensemble rows; ``ensemble_members`` describes the R bases
    (name, base_sha256) for the report. The baseline is the latest frame's K modes. Agents
    are processed in chunks of ``chunk`` to bound memory.
    """
    if gt is None:
        raise EvaluationError(f"the {dataset.split} split has no ground truth to evaluate "
                              "against (the test split is for `submit` only)")
    m, k, h = variant.num_frames, variant.num_modes, variant.eval_steps
    check_shape("candidates", candidates, (None, m, k, h, 2))
    s = len(candidates)
    check_shape("candidate logits", logits, (s, m, k))
    check_shape("ground truth", gt, (s, h, 2))
    mask = np.ones((s, h), dtype=bool) if gt_mask is None else np.asarray(gt_mask, dtype=bool)
    check_shape("ground-truth mask", mask, (s, h))
    if len(scenario_ids) != s:
        raise EvaluationError(f"{len(scenario_ids)} scenario ids for {s} scenarios")
    ensemble_rows = {}
    if ensemble is not None:
        check_shape("ensemble candidates", ensemble[0], (s, None, k, h, 2))
        check_shape("ensemble logits", ensemble[1], ensemble[0].shape[:3])
        ensemble_rows = {MODEL_ENS + m: BASELINES[m] for m in ENSEMBLE_TRAJECTORY_METHODS}
    for name, (traj, lg) in learned.items():
        if name == BASELINE or name in BASELINES or name in ensemble_rows:
            raise EvaluationError(f"learned row {name!r} clashes with a built-in row")
        check_shape(f"{name} trajectories", traj, (s, k, h, 2))
        check_shape(f"{name} logits", lg, (s, k))
    kept = kept_agents(mask)
    if not kept.any():
        raise EvaluationError(f"no scenario of the {dataset.split} split has a valid "
                              "ground-truth step; is this the test split?")
    score = SCORERS[variant.dataset.name]

    parts: dict[str, list[AgentMetrics]] = {}
    for lo in range(0, s, chunk):
        sl = slice(lo, lo + chunk)
        if not kept[sl].any():
            continue
        where = f"(scenarios from {lo})"
        check_finite(f"candidates {where}", candidates[sl])
        check_finite(f"candidate logits {where}", logits[sl])
        for name, (traj, lg) in learned.items():
            check_finite(f"{name} trajectories {where}", traj[sl])
            check_finite(f"{name} logits {where}", lg[sl])
        preds = {BASELINE: (candidates[sl, -1], softmax(logits[sl, -1]))}
        for name, method in BASELINES.items():
            preds[name] = method(candidates[sl], logits[sl])
        for name, method in ensemble_rows.items():
            # The R models take the place of the M frames: each model's softmax, pooled.
            preds[name] = method(ensemble[0][sl], ensemble[1][sl])
        for name, (traj, lg) in learned.items():
            preds[name] = (traj[sl], softmax(lg[sl]))
        for name, (traj, prob) in preds.items():
            parts.setdefault(name, []).append(score(traj, prob, gt[sl], mask[sl]))
    rows = {name: {metric: np.concatenate([p[metric] for p in chunks]) for metric in METRICS}
            for name, chunks in parts.items()}
    ids = [sid for sid, keep in zip(scenario_ids, kept, strict=True) if keep]
    report = build_report(variant, rows, dataset=dataset,
                          learned=[n for n in learned if _kind(n) == "learned"],
                          ensemble_members=ensemble_members, num_dropped=int((~kept).sum()),
                          n_resamples=n_resamples, seed=seed, figures=figures)
    return Evaluation(report=report, rows=rows, scenario_ids=ids, kept=kept)


def _kind(name: str) -> str:
    if name == BASELINE:
        return "baseline"
    if name.startswith(MODEL_ENS):
        return "model_ensemble"
    if name.startswith(DUAL_ENS):
        return "dual_ensemble"
    return "trajectory" if name in TRAJECTORY_METHODS else "learned"


def _paper_block(key: str) -> dict[str, Any]:
    table = PAPER_TABLES[key]
    return {"table": key, "label": table["label"], "title": table["title"],
            "setting": table["setting"], "source": "the paper's figures, not ours",
            "rows": [{"name": name, **dict(zip(PAPER_METRICS, values, strict=True)),
                      "ours": ours} for name, values, ours in table["rows"]]}


def _difference_dicts(per: Mapping[str, Any]) -> dict[str, dict[str, float]]:
    """``{metric: PairedDifference}`` as JSON-ready dicts, with the relative difference."""
    return {m: {**asdict(d), "relative": d.relative} for m, d in per.items()}


def build_report(variant: Variant, rows: Mapping[str, Mapping[str, NDArray]], *,
                 dataset: DatasetInfo, learned: Sequence[str] | None = None,
                 baseline: str = BASELINE, ensemble_members: Sequence[Mapping[str, str]] = (),
                 num_dropped: int = 0, n_resamples: int = N_RESAMPLES, seed: int = SEED,
                 level: float = LEVEL, figures: Sequence[str | Path] = ()) -> dict[str, Any]:
    """The report as a JSON-ready dict from ``rows[method][metric]`` (arrays over the same
    scenarios, :data:`METRICS` each). ``learned`` lists the temporal learned rows (default:
    every row that is neither the baseline, a trajectory-level method nor a model-ensemble
    row). Model-ensemble rows (``MODEL_ENS``, ``DUAL_ENS`` names) get the ensembling table,
    laid out like the paper's Table VII."""
    if baseline not in rows:
        raise EvaluationError(f"rows lack the baseline {baseline!r}")
    learned = [n for n in rows if _kind(n) == "learned"] if learned is None else list(learned)
    unknown = [n for n in learned if n not in rows]
    if unknown:
        raise EvaluationError(f"learned rows {unknown} have no metrics")
    others = {name: r for name, r in rows.items() if name != baseline}
    diffs = paired_differences(rows[baseline], others, n_resamples, seed, level)
    # Each temporal row against its latest-frame-only control: what the earlier frames add.
    contrasts = {}
    for name in rows:
        temporal = name.removeprefix(LATEST_ONLY)
        if name.startswith(LATEST_ONLY) and temporal in rows:
            per = paired_differences(rows[name], {temporal: rows[temporal]}, n_resamples, seed,
                                     level)[temporal]
            contrasts[temporal] = {"control": name, **_difference_dicts(per)}
    traj_rows = [baseline] + [n for n in TRAJECTORY_METHODS if n in rows]
    # The paper's main comparison is its element-wise-add row; without one, the first learned.
    main = [baseline] + ([LEARNED_ADD] if LEARNED_ADD in learned else learned[:1])
    tables = {"trajectory_aggregation": traj_rows, "learned_aggregation": [baseline, *learned],
              "main": main}
    model_rows = [n for n in rows if _kind(n) == "model_ensemble"]
    dual_rows = [n for n in rows if _kind(n) == "dual_ensemble"]
    if model_rows or dual_rows:
        tables["ensembling"] = [baseline, *model_rows, *main[1:], *dual_rows]
    beside = PAPER_BESIDE.get(variant.name, {})
    shown = {beside[t] for t in tables if t in beside}
    return {
        "variant": {"name": variant.name, "dataset": variant.dataset.name,
                    "observed_steps": variant.num_historical_steps,
                    "predicted_steps": variant.num_future_steps, "frames": variant.num_frames,
                    "modes": variant.num_modes, "evaluated_steps": variant.eval_steps,
                    "eval_interval": list(variant.eval_interval)},
        "dataset": asdict(dataset),
        "ensemble_members": [dict(m) for m in ensemble_members],
        "num_scenarios_scored": int(len(rows[baseline][METRICS[0]])),
        "num_scenarios_dropped": num_dropped,
        "conventions": [METRIC_SOURCES[variant.dataset.name], *CONVENTIONS],
        "baseline": baseline,
        "methods": {name: {"label": METHOD_LABELS.get(name, name), "kind": _kind(name),
                           "means": summarise({m: r[m] for m in METRICS})}
                    for name, r in rows.items()},
        "bootstrap": {"n_resamples": n_resamples, "seed": seed, "level": level},
        "paired_differences": {name: _difference_dicts(per) for name, per in diffs.items()},
        "contrasts": contrasts,
        "miss_counts": {name: asdict(miss_counts(rows[baseline]["minFDE6"], r["minFDE6"]))
                        for name, r in others.items()},
        "tables": {name: {"rows": names, "paper": _paper_block(beside[name])
                          if name in beside else None} for name, names in tables.items()},
        "paper_context": [_paper_block(key) for key in PAPER_CONTEXT.get(variant.name, ())
                          if key not in shown],
        "figures": [str(f) for f in figures],
    }


TABLE_TITLES = {
    "trajectory_aggregation": "Trajectory-level aggregation",
    "learned_aggregation": "Learning-based aggregation operations",
    "main": "Main comparison",
    "ensembling": "Model and dual ensembling",
}
#: The ensembling table's columns: the paper's three metrics, then their paired differences.
ENSEMBLE_METRICS = ("minADE6", "minFDE6", "MR6")


def _fmt(metric: str, value: float) -> str:
    return f"{100 * value:.2f}%" if metric in ("MR6", "MissRate") else f"{value:.3f}"


def _fmt_diff(metric: str, d: Mapping[str, float]) -> str:
    # Like the paper: MR6 changes in percentage points, distances also relative to baseline.
    if metric == "MR6":
        return (f"{100 * d['difference']:+.2f} pp "
                f"[{100 * d['low']:+.2f}, {100 * d['high']:+.2f}]")
    return (f"{d['difference']:+.3f} ({100 * d['relative']:+.1f}%) "
            f"[{d['low']:+.3f}, {d['high']:+.3f}]")


def _paper_markdown(block: Mapping[str, Any], report: Mapping[str, Any]) -> list[str]:
    lines = [f"*The paper's Table {block['table']} ({block['title']}; {block['setting']}): "
             "the paper's figures, not ours.*", "",
             "| Paper's method | minADE | minFDE | MissRate | our counterpart |",
             "|---|---|---|---|---|"]
    for row in block["rows"]:
        ours = row["ours"] if row["ours"] in report["methods"] else None
        lines.append(f"| {row['name']} | {row['minADE']:.2f} | {row['minFDE']:.2f} | "
                     f"{_fmt('MissRate', row['MissRate'])} | {ours or '-'} |")
    return lines + [""]


def _rows(report: Mapping[str, Any], names: Sequence[str]) -> list[str]:
    """A table of every metric's mean."""
    lines = ["| Method | " + " | ".join(METRIC_LABELS[m] for m in METRICS) + " |",
             "|---" * (len(METRICS) + 1) + "|"]
    for name in names:
        means = report["methods"][name]["means"]
        lines.append(f"| {report['methods'][name]['label']} (`{name}`) | "
                     + " | ".join(_fmt(m, means[m]) for m in METRICS) + " |")
    return lines


def _ensemble_rows(report: Mapping[str, Any], names: Sequence[str]) -> list[str]:
    """The paper's three metrics and their paired differences vs the baseline."""
    lines = ["| Method | " + " | ".join(METRIC_LABELS[m] for m in ENSEMBLE_METRICS) + " | "
             + " | ".join(f"{METRIC_LABELS[m]} vs baseline [95% CI]" for m in ENSEMBLE_METRICS)
             + " |", "|---" * (2 * len(ENSEMBLE_METRICS) + 1) + "|"]
    for name in names:
        means = report["methods"][name]["means"]
        diffs = report["paired_differences"].get(name)
        lines.append(f"| {report['methods'][name]['label']} (`{name}`) | "
                     + " | ".join(_fmt(m, means[m]) for m in ENSEMBLE_METRICS) + " | "
                     + " | ".join(_fmt_diff(m, diffs[m]) if diffs else "-"
                                  for m in ENSEMBLE_METRICS) + " |")
    return lines


def to_markdown(report: Mapping[str, Any], link_base: str | Path | None = None) -> str:
    """The report as Markdown; figure links are made relative to ``link_base`` if given."""
    v, d, b = report["variant"], report["dataset"], report["bootstrap"]
    kind = "synthetic" if d["synthetic"] else f"real {DATASET_LABELS[v.get('dataset', 'av2')]}"
    lo, hi = v["eval_interval"]
    lines = [f"# Temporal ensembling, variant {v['name']}: {d['split']} report", ""]
    if "base" in report:
        lines.append(_base_line(report["base"], report.get("diagnostics", {})))
    if "selection" in report:
        lines.append(_selection_line(report["selection"]))
    lines += [f"- Variant: observes {v['observed_steps']} steps, predicts {v['predicted_steps']}; "
             f"{v['frames']} frames x {v['modes']} modes; evaluated on future steps [{lo}, {hi})"
             f" ({v['evaluated_steps']} steps).",
             f"- Data: {kind}, split `{d['split']}`, {d['num_scenarios']} scenarios"
             + (f" ({d['source']})" if d["source"] else "") + "; "
             f"{report['num_scenarios_scored']} scored, {report['num_scenarios_dropped']} "
             "dropped (no valid ground-truth step)." + (f" {d['notes']}" if d["notes"] else ""),
             f"- Baseline: `{report['baseline']}`. Intervals: {100 * b['level']:g}% bootstrap "
             f"over scenarios, {b['n_resamples']} resamples, seed {b['seed']}."]
    if report["ensemble_members"]:
        names = ", ".join(f"`{m['name']}` ({m['base_sha256'][:12]})"
                          for m in report["ensemble_members"])
        lines.append(f"- Model ensemble: {len(report['ensemble_members'])} bases, the primary "
                     f"first (its scene encoding and decoder weights serve the learned "
                     f"ensemble rows): {names}.")
    lines.append("")
    for key, table in report["tables"].items():
        beside = f" (like the paper's Table {table['paper']['table']})" if table["paper"] else ""
        lines += [f"## {TABLE_TITLES[key]}{beside}", "", "*Ours:*", ""]
        lines += _ensemble_rows(report, table["rows"]) if key == "ensembling" else _rows(
            report, table["rows"])
        lines.append("")
        if table["paper"] is not None:
            lines += _paper_markdown(table["paper"], report)
    lines += ["## Paired differences vs the baseline", "",
              "Method minus baseline, mean over scenarios (relative to the baseline) [95% "
              "interval]; negative is better. MR6 in percentage points.", "",
              "| Method | " + " | ".join(METRIC_LABELS[m] for m in METRICS) + " |",
              "|---" * (len(METRICS) + 1) + "|"]
    for name, per in report["paired_differences"].items():
        lines.append(f"| `{name}` | " + " | ".join(_fmt_diff(m, per[m]) for m in METRICS) + " |")
    if report.get("contrasts"):
        lines += ["", "## The frames against the decoder's extra training", "",
                  "Each temporal decoder minus its control (the same recipe fed the latest "
                  "frame alone), paired per scenario [95% interval]: what the "
                  f"{v['frames'] - 1} earlier frames add beyond training the decoder on the "
                  "cache.", "",
                  "| Method - control | " + " | ".join(METRIC_LABELS[m] for m in METRICS)
                  + " |", "|---" * (len(METRICS) + 1) + "|"]
        for name, c in report["contrasts"].items():
            lines.append(f"| `{name}` - `{c['control']}` | "
                         + " | ".join(_fmt_diff(m, c[m]) for m in METRICS) + " |")
    lines += ["", "## Missing behaviours", "",
              f"Scenarios by miss (minFDE6 > {MISS_THRESHOLD_M:g} m), baseline vs method.", "",
              "| Method | baseline misses, method hits | baseline hits, method misses | "
              "both miss | scenarios |", "|---|---|---|---|---|"]
    for name, c in report["miss_counts"].items():
        lines.append(f"| `{name}` | {c['baseline_miss_method_hit']} | "
                     f"{c['baseline_hit_method_miss']} | {c['both_miss']} | "
                     f"{c['num_scenarios']} |")
    lines.append("")
    if "diagnostics" in report:
        lines += diagnostics_markdown(report["diagnostics"])
    if report["paper_context"]:
        lines += ["## More of the paper's figures (for context)", ""]
        for block in report["paper_context"]:
            lines += _paper_markdown(block, report)
    if report["figures"]:
        links = [Path(os.path.relpath(f, link_base)) if link_base else Path(f)
                 for f in report["figures"]]
        lines += ["## Figures", ""] + [f"![{f.stem}]({f.as_posix()})" for f in links]
        lines.append("")
    lines += ["## Conventions", ""] + [f"- {c}" for c in report["conventions"]]
    return "\n".join(lines) + "\n"


def named_split(s: Mapping[str, Any] | str | None) -> dict[str, Any] | None:
    """A selection entry as ``{"split", "shard_fingerprint", "world_seed"}``; reports written
    before splits were named by their shards hold the bare name."""
    if isinstance(s, str):
        return {"split": s, "shard_fingerprint": None, "world_seed": None}
    return None if s is None else dict(s)


def split_label(s: Mapping[str, Any] | str | None) -> str:
    """E.g. "`select` (world seed 6113, shards `76c92a35`)"."""
    s = named_split(s)
    if s is None:
        return "unknown (trained elsewhere)"
    where = [] if s["world_seed"] is None else [f"world seed {s['world_seed']}"]
    fp = s["shard_fingerprint"]
    where.append(f"shards `{fp[:8]}`" if fp else "shards not recorded")
    return f"`{s['split']}` ({', '.join(where)})"


def same_split(a: Mapping[str, Any] | str | None, b: Mapping[str, Any] | str | None
               ) -> bool | None:
    """Whether two entries are one split: by their shards when both are known, else None
    when the names agree (it may be) and False when they differ."""
    a, b = named_split(a), named_split(b)
    if a is None or b is None:
        return False
    if a["shard_fingerprint"] and b["shard_fingerprint"]:
        return a["shard_fingerprint"] == b["shard_fingerprint"]
    return None if a["split"] == b["split"] else False


def _base_line(base: Mapping[str, Any], diag: Mapping[str, Any]) -> str:
    """Which base checkpoint every row stands on, and whether its modes pass the collapse
    rule on the scored split (the first thing to know of a base)."""
    text = f"- Base checkpoint: `{base['path']}`, sha256 `{base['sha256'][:12]}…`"
    c = diag.get("base_coverage")
    if c is None:
        return text + "."
    verdict = ("are **collapsed** by" if c["collapsed"] else "pass")
    return (text + f"; at the latest frame its {len(c['win_shares'])} modes {verdict} the "
            f"collapse rule of `model/metrics.py` (minFDE6/minFDE1 {c['fde6_over_fde1']:.2f}, "
            f"{c['effective_modes']:.2f} effective modes; see the diagnostics).")


def _selection_line(sel: Mapping[str, Any]) -> str:
    chosen = [("the base", sel["base"])] + [(f"`{n}`", s) for n, s in sel["decoders"].items()]
    text = ("- Selection: checkpoints chosen on "
            + "; ".join(f"{who}: {split_label(split)}" for who, split in chosen)
            + f"; scored on {split_label(sel['scored'])}.")
    same = [who for who, split in chosen if same_split(split, sel["scored"])]
    maybe = [who for who, split in chosen if same_split(split, sel["scored"]) is None]
    if same:
        text += (f" **{', '.join(same)} chosen on the scored split itself: its rows are "
                 "optimistic.**")
    if maybe:
        text += (f" {', '.join(maybe)}: chosen on a split of the scored one's name whose "
                 "shards are not recorded; it may be the scored split itself.")
    if not same and not maybe and all(split is not None for _, split in chosen):
        scored = named_split(sel["scored"])["split"]
        text += f" Nothing was chosen on `{scored}`, the split scored here."
    return text


def diagnostics_markdown(diag: Mapping[str, Any]) -> list[str]:
    """The headroom and diagnostics section (``pipeline.evaluate.diagnostics.diagnose``)."""
    o, base, cv = diag["oracle"], diag["latest_frame"], diag["constant_velocity"]
    n = o["pool"]
    lines = ["## Headroom and diagnostics", "",
             "| Predictions | minADE | minFDE | MR |", "|---|---|---|---|",
             f"| constant velocity (1 mode) | {cv['minADE6']:.3f} | {cv['minFDE6']:.3f} | "
             f"{100 * cv['MR6']:.2f}% |",
             f"| latest frame's 6 modes (`single_frame`) | {base['minADE6']:.3f} | "
             f"{base['minFDE6']:.3f} | {100 * base['MR6']:.2f}% |",
             f"| oracle: best of all {n} frame candidates | {o[f'minADE{n}']:.3f} | "
             f"{o[f'minFDE{n}']:.3f} | {100 * o[f'MR{n}']:.2f}% |", "",
             f"The oracle bounds any aggregation that picks among the candidates: at most "
             f"{base['minFDE6'] - o[f'minFDE{n}']:.3f} m of minFDE and "
             f"{100 * (base['MR6'] - o[f'MR{n}']):.2f} points of MR below the latest frame.", "",
             "Each frame alone (its 6 modes, the same evaluated steps), and how far its mode "
             "endpoints lie from the latest frame's (mean distance to the nearest one):", "",
             "| Frame | step | agents | minFDE6 | MR6 | distance to latest (m) |",
             "|---|---|---|---|---|---|"]
    for f, gap in zip(diag["per_frame"], diag["diversity_m"], strict=True):
        lines.append(f"| {f['frame']} | {f['step']} | {f['agents']} | {f['minFDE6']:.3f} | "
                     f"{100 * f['MR6']:.2f}% | {gap:.3f} |")
    if "missing_behaviours" in diag:
        mb = diag["missing_behaviours"]
        recovered = ", ".join(f"`{n}` {100 * r:.1f}%" for n, r in mb["recovered"].items())
        lines += ["", f"Missing behaviours: of {mb['agents']} agents the base predicted at "
                  f"t-1 and t, {mb['hit_then_missed']} ({100 * mb['rate']:.1f}%) are hit by its "
                  "6 modes at t-1 and missed at t" + (f"; recovered at t by {recovered}"
                                                      if recovered else "") + ". The base's "
                  "most likely trajectory moves "
                  f"{diag['consistency_m']['single_frame']:.3f} m on average between t-1 and t "
                  "over the evaluated steps."]
        across = diag["consistency_m"].get("across_caches")
        if across:
            moves = ", ".join(f"`{n}` {m:.3f} m" for n, m in across.items())
            lines += ["", "Consistency between t-1 and t (each row's most likely trajectory, "
                      f"from the cache one step back): {moves}."]
    if "base_coverage" in diag:
        c = diag["base_coverage"]
        verdict = ("**collapsed**" if c["collapsed"] else "not collapsed")
        shares = ", ".join(f"{100 * x:.0f}%" for x in c["win_shares"])
        lines += ["", f"The base's modes at the latest frame: minFDE6 {c['minFDE6']:.3f} m "
                  f"against minFDE1 {c['minFDE1']:.3f} m (ratio {c['fde6_over_fde1']:.2f}), "
                  f"mode endpoints {c['spread_m']:.2f} m apart on average, wins per mode "
                  f"{shares} ({c['effective_modes']:.2f} effective modes): {verdict} by the "
                  f"rule of `model/metrics.py` (ratio above {COLLAPSE_MAX_FDE_RATIO}, or "
                  f"fewer than {COLLAPSE_MIN_EFFECTIVE_MODES_SHARE:.0%} of the modes winning "
                  "in effect)."]
    if diag["gains"]:
        lines += ["", "Zero-initialised post-norm gains of the cross-attention aggregation "
                  "layer after training (RMS; 0 means the branch is shut):", "",
                  "| Decoder | attn weight | attn bias | ff weight | ff bias |",
                  "|---|---|---|---|---|"]
        for name, g in diag["gains"].items():
            lines.append(f"| `{name}` | {g['attn_postnorm.weight']:.4f} | "
                         f"{g['attn_postnorm.bias']:.4f} | {g['ff_postnorm.weight']:.4f} | "
                         f"{g['ff_postnorm.bias']:.4f} |")
    return lines + [""]


def write_report(report: Mapping[str, Any], out_dir: str | Path, stem: str | None = None
                 ) -> tuple[Path, Path]:
    """Write ``<stem>.md`` and ``.json`` under ``out_dir`` (default stem
    ``<variant>-<split>``); returns both paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stem = stem or f"{report['variant']['name']}-{report['dataset']['split']}"
    md, js = out / f"{stem}.md", out / f"{stem}.json"
    md.write_text(to_markdown(report, link_base=out))
    js.write_text(json.dumps(report, indent=2) + "\n")
    return md, js

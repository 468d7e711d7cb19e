"""Report figures: qualitative cases like the paper's Fig. 6 and a bar chart of the metrics.

Figures are built on ``matplotlib.figure.Figure`` with the Agg canvas, never pyplot, so no
global backend or figure state is touched.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import NDArray

from pipeline.evaluate.errors import EvaluationError
from pipeline.evaluate.metrics import METRICS, MISS_THRESHOLD_M

# Fig. 6's colour code; the map and history are not coloured in the paper.
COLOURS = {"lane": "#d9d9d9", "candidate": "#9e9e9e", "history": "#404040",
           "gt": "#d62728", "single_frame": "#ff7f0e", "learned": "#1f77b4"}


def _new_figure(size: tuple[float, float]) -> Figure:
    fig = Figure(figsize=size, dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", bbox_inches="tight")
    return path


def plot_case(target: Axes | str | Path, lanes: Sequence[NDArray], history: NDArray,
              gt: NDArray, single_frame: NDArray, learned: NDArray, candidates: NDArray,
              title: str | None = None, margin: float = 10.0) -> Path | None:
    """Draw one scenario in the world frame like the paper's Fig. 6.

    ``lanes``: polylines ``[n, 2]``; ``history [T, 2]``; ``gt [H, 2]``; ``single_frame`` and
    ``learned [K, H, 2]``; ``candidates [M*K, H, 2]``. Draws on the given axes, or into a new
    figure saved as PNG at the given path (which is returned). The view is fitted to the
    agent's trajectories plus ``margin`` metres.
    """
    shapes = {"history": (history, 2), "gt": (gt, 2), "single_frame": (single_frame, 3),
              "learned": (learned, 3), "candidates": (candidates, 3)}
    for name, (array, ndim) in shapes.items():
        if np.ndim(array) != ndim or np.shape(array)[-1] != 2:
            raise EvaluationError(f"{name} has shape {list(np.shape(array))}, expected "
                                  f"{ndim} dims ending in 2")
    fig = None
    if isinstance(target, Axes):
        ax = target
    else:
        fig = _new_figure((6.0, 6.0))
        ax = fig.add_subplot()
    for lane in lanes:
        ax.plot(lane[:, 0], lane[:, 1], color=COLOURS["lane"], lw=1.0, zorder=1)
    for c in candidates:
        ax.plot(c[:, 0], c[:, 1], color=COLOURS["candidate"], lw=0.6, alpha=0.5, zorder=2)
    ax.plot(history[:, 0], history[:, 1], color=COLOURS["history"], lw=1.5, zorder=3,
            label="history")
    for name, modes in (("single_frame", single_frame), ("learned", learned)):
        for i, t in enumerate(modes):
            ax.plot(t[:, 0], t[:, 1], color=COLOURS[name], lw=1.4, zorder=4,
                    label=("single frame" if name == "single_frame" else "learned aggregation")
                    if i == 0 else None)
            ax.scatter(t[-1, 0], t[-1, 1], color=COLOURS[name], s=10, zorder=4)
    ax.plot(gt[:, 0], gt[:, 1], color=COLOURS["gt"], lw=2.0, zorder=5, label="ground truth")
    ax.scatter(gt[-1, 0], gt[-1, 1], color=COLOURS["gt"], s=16, zorder=5)
    focus = np.concatenate([history, gt, single_frame.reshape(-1, 2), learned.reshape(-1, 2)])
    lo, hi = focus.min(axis=0) - margin, focus.max(axis=0) + margin
    half = (hi - lo).max() / 2
    mid = (lo + hi) / 2
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=9)
    ax.legend(loc="lower right", fontsize=7, framealpha=0.8)
    return _save(fig, target) if fig is not None else None


def select_cases(baseline_minfde: NDArray, method_minfde: NDArray, n: int,
                 threshold: float = MISS_THRESHOLD_M) -> NDArray[np.intp]:
    """Up to ``n`` scenario indices the baseline misses (minFDE > threshold) and the method
    hits, largest improvement first (ties by index)."""
    base = np.asarray(baseline_minfde, dtype=np.float64)
    method = np.asarray(method_minfde, dtype=np.float64)
    if base.shape != method.shape or base.ndim != 1:
        raise EvaluationError(f"minFDE arrays {base.shape} and {method.shape} are not paired")
    idx = np.flatnonzero((base > threshold) & (method <= threshold))
    order = np.argsort(-(base[idx] - method[idx]), kind="stable")
    return idx[order[:n]]


def plot_metric_bars(means: Mapping[str, Mapping[str, float]], path: str | Path,
                     metrics: Sequence[str] = METRICS, title: str | None = None) -> Path:
    """One panel per metric, one bar per method: ``means[method][metric]``. Saves a PNG."""
    if not means:
        raise EvaluationError("no methods to plot")
    names = list(means)
    fig = _new_figure((2.6 * len(metrics), 3.4))
    axes = fig.subplots(1, len(metrics), squeeze=False)[0]
    colours = [f"C{i % 10}" for i in range(len(names))]
    for ax, metric in zip(axes, metrics, strict=True):
        values = [means[name][metric] for name in names]
        ax.bar(range(len(names)), values, color=colours)
        ax.set_title(metric, fontsize=9)
        ax.set_xticks(range(len(names)), names, rotation=60, ha="right", fontsize=7)
        ax.tick_params(axis="y", labelsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_per_frame(diagnostics: Mapping, path: str | Path) -> Path:
    """minFDE6 of each frame alone and the frames' endpoint distance to the latest frame's,
    with the latest frame's 6 and the oracle over all candidates as lines. Saves a PNG."""
    frames = diagnostics["per_frame"]
    labels = [f["frame"] for f in frames]
    fig = _new_figure((8.0, 3.2))
    left, right = fig.subplots(1, 2)
    left.plot(labels, [f["minFDE6"] for f in frames], "o-", color="C0", label="frame alone")
    oracle = diagnostics["oracle"]
    left.axhline(oracle[f"minFDE{oracle['pool']}"], color="C2", ls="--",
                 label=f"oracle over all {oracle['pool']}")
    left.set_title("minFDE6 of each frame (same evaluated steps)", fontsize=9)
    left.legend(fontsize=7)
    right.bar(labels, diagnostics["diversity_m"], color="C1")
    right.set_title("mode endpoints' distance to the latest frame's (m)", fontsize=9)
    for ax in (left, right):
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    return _save(fig, path)

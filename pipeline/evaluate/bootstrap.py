"""Paired comparison of each method with the baseline, over scenarios.

One focal agent per scenario, so scenarios and agents are the same rows. For every method and
metric the per-scenario difference ``method - baseline`` is averaged; its 95% interval is the
percentile interval of that mean over bootstrap resamples of scenarios. One fixed set of
resamples (from ``seed``) serves every method and metric, so intervals are reproducible and
comparable across rows.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.evaluate.errors import EvaluationError
from pipeline.evaluate.metrics import MISS_THRESHOLD_M

N_RESAMPLES = 2000
SEED = 0
LEVEL = 0.95
#: Resamples drawn at once: bounds the [chunk, S] count matrix.
_CHUNK = 200


@dataclass(frozen=True)
class PairedDifference:
    """Mean of ``method - baseline`` over scenarios with its bootstrap interval."""

    baseline: float
    method: float
    difference: float
    low: float
    high: float

    @property
    def relative(self) -> float:
        """Difference as a fraction of the baseline's value (NaN for a zero baseline)."""
        return self.difference / self.baseline if self.baseline else float("nan")


@dataclass(frozen=True)
class MissCounts:
    """Scenarios by whether the baseline and the method miss (minFDE > threshold)."""

    baseline_miss_method_hit: int
    baseline_hit_method_miss: int
    both_miss: int
    num_scenarios: int


def _resample_counts(n: int, n_resamples: int, seed: int) -> Iterator[NDArray[np.float64]]:
    """How often each of ``n`` rows is drawn, per resample: ``[chunk, n]`` blocks."""
    rng = np.random.default_rng(seed)
    for lo in range(0, n_resamples, _CHUNK):
        b = min(_CHUNK, n_resamples - lo)
        draws = rng.integers(0, n, size=(b, n)) + n * np.arange(b)[:, None]
        yield np.bincount(draws.reshape(-1), minlength=b * n).reshape(b, n).astype(np.float64)


def bootstrap_means(values: NDArray, n_resamples: int = N_RESAMPLES, seed: int = SEED
                    ) -> NDArray[np.float64]:
    """Column means of ``values [S, C]`` under ``n_resamples`` resamples of its rows:
    ``[n_resamples, C]``. The same ``seed`` and S give the same resamples."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or values.shape[0] == 0:
        raise EvaluationError(f"need values [S, C] with S > 0, got {list(values.shape)}")
    n = values.shape[0]
    return np.concatenate([c @ values / n for c in _resample_counts(n, n_resamples, seed)])


def paired_differences(baseline: Mapping[str, NDArray],
                       methods: Mapping[str, Mapping[str, NDArray]],
                       n_resamples: int = N_RESAMPLES, seed: int = SEED, level: float = LEVEL
                       ) -> dict[str, dict[str, PairedDifference]]:
    """``methods[name][metric]`` vs ``baseline[metric]`` (arrays [S], rows paired by scenario)
    for every metric of the baseline: ``{name: {metric: PairedDifference}}``."""
    metrics = list(baseline)
    base = np.stack([np.asarray(baseline[m], dtype=np.float64) for m in metrics], axis=1)
    columns = []
    for name, rows in methods.items():
        missing = [m for m in metrics if m not in rows]
        if missing:
            raise EvaluationError(f"method {name!r} lacks metrics {missing}")
        values = np.stack([np.asarray(rows[m], dtype=np.float64) for m in metrics], axis=1)
        if values.shape != base.shape:
            raise EvaluationError(f"method {name!r} has {values.shape[0]} scenarios, the "
                                  f"baseline {base.shape[0]}: rows must be paired")
        columns.append(values - base)
    if not columns:
        return {}
    diff = np.concatenate(columns, axis=1)  # [S, methods * metrics]
    means = bootstrap_means(diff, n_resamples, seed)
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(means, [tail, 1.0 - tail], axis=0)
    point = diff.mean(axis=0)
    base_mean = base.mean(axis=0)
    out: dict[str, dict[str, PairedDifference]] = {}
    for i, name in enumerate(methods):
        out[name] = {}
        for j, metric in enumerate(metrics):
            c = i * len(metrics) + j
            out[name][metric] = PairedDifference(
                baseline=float(base_mean[j]), method=float(base_mean[j] + point[c]),
                difference=float(point[c]), low=float(low[c]), high=float(high[c]))
    return out


def miss_counts(baseline_minfde: NDArray, method_minfde: NDArray,
                threshold: float = MISS_THRESHOLD_M) -> MissCounts:
    """Count the missing behaviours each side recovers, from paired minFDE6 ``[S]`` arrays."""
    base = np.asarray(baseline_minfde) > threshold
    method = np.asarray(method_minfde) > threshold
    if base.shape != method.shape:
        raise EvaluationError(f"minFDE arrays of {base.shape} and {method.shape} are not paired")
    return MissCounts(baseline_miss_method_hit=int((base & ~method).sum()),
                      baseline_hit_method_miss=int((~base & method).sum()),
                      both_miss=int((base & method).sum()), num_scenarios=int(base.size))

"""Paired differences over agents clustered in scenarios, with decoder seeds (study v3).

Several agents of one scenario share its scene, so they are not independent draws: the
interval resamples scenarios (a cluster bootstrap), each drawn scenario bringing all its
agents. A seed-averaged difference also varies with the decoders' training seeds, which the
scenarios do not resample; its standard error adds that spread (``SeededDifference``).
The 80%-power minimum detectable effect of a two-sided 5% test is ``MDE_FACTOR`` standard
errors (z 0.975 + z 0.80).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.evaluate.bootstrap import N_RESAMPLES, SEED, _resample_counts
from pipeline.evaluate.errors import EvaluationError

Z_975, Z_80 = 1.959964, 0.841621
MDE_FACTOR = Z_975 + Z_80


@dataclass(frozen=True)
class Clusters:
    """Which scenario each of A agents belongs to: ``index [A]`` in 0..J-1."""

    index: NDArray[np.int64]
    count: int  # J

    @classmethod
    def of(cls, scenario_ids: Sequence[str]) -> Clusters:
        _, index = np.unique(np.asarray(scenario_ids), return_inverse=True)
        return cls(index.reshape(-1).astype(np.int64), int(index.max(initial=-1)) + 1)

    def sums(self, values: NDArray) -> NDArray[np.float64]:
        """Per-scenario sums of ``values [A, C]`` -> ``[J, C]``."""
        values = np.asarray(values, dtype=np.float64)
        out = np.zeros((self.count, values.shape[1]))
        np.add.at(out, self.index, values)
        return out

    def sizes(self) -> NDArray[np.float64]:
        return np.bincount(self.index, minlength=self.count).astype(np.float64)


def cluster_means(values: NDArray, clusters: Clusters, n_resamples: int = N_RESAMPLES,
                  seed: int = SEED) -> NDArray[np.float64]:
    """Agent means of each column of ``values [A, C]`` under resamples of the scenarios:
    ``[n_resamples, C]`` (a ratio estimator: drawn agents' sum over drawn agents' count).
    The same ``seed`` and J give the same resamples for every column and call."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or values.shape[0] != clusters.index.size or clusters.count == 0:
        raise EvaluationError(f"need values [A, C] over the {clusters.index.size} clustered "
                              f"agents, got {list(values.shape)}")
    sums, sizes = clusters.sums(values), clusters.sizes()
    return np.concatenate([(c @ sums) / (c @ sizes)[:, None]
                           for c in _resample_counts(clusters.count, n_resamples, seed)])


def design_effect(values: NDArray, clusters: Clusters, n_resamples: int = N_RESAMPLES,
                  seed: int = SEED, means: NDArray | None = None) -> float:
    """How much clustering inflates the variance of the mean of ``values [A]``: the cluster
    bootstrap's variance over the variance the A agents would give as independent draws.
    ``means``: that bootstrap's resampled means of ``values``, when already drawn."""
    values = np.asarray(values, dtype=np.float64)
    naive = values.var(ddof=1) / values.size
    if means is None:
        means = cluster_means(values[:, None], clusters, n_resamples, seed)[:, 0]
    return float(means.var(ddof=1) / naive) if naive > 0 else float("nan")


def reading(low: float, high: float) -> str:
    """The protocols' reading of a 95% interval of a difference (negative is better)."""
    if high < 0:
        return "improvement"
    if low > 0:
        return "degradation"
    return "no resolved difference"


@dataclass(frozen=True)
class SeededDifference:
    """``arm - control``, seed by seed paired (the same seed's pair shares init and data
    order), averaged over S seeds, over A agents of J scenarios.

    ``se_val`` is the cluster bootstrap's standard error of the seed-averaged difference
    with the decoders held fixed; ``seed_sd`` is the standard deviation over seeds of each
    seed's mean difference. ``se = sqrt(se_val^2 + seed_sd^2 / S)``: the val sample and
    the training seeds as independent sources. The interval is ``difference +- 1.96 se``
    and the MDE ``MDE_FACTOR * se``. With S = 1 ``seed_sd`` is unknown (NaN) and the
    seed term is left out, which the report says.
    """

    difference: float
    se_val: float
    seed_sd: float
    seeds: int
    agents: int
    scenarios: int
    design_effect: float
    per_seed: tuple[float, ...]
    per_seed_low: tuple[float, ...]
    per_seed_high: tuple[float, ...]

    @property
    def se(self) -> float:
        seed_term = 0.0 if self.seeds < 2 else self.seed_sd ** 2 / self.seeds
        return float(np.sqrt(self.se_val ** 2 + seed_term))

    @property
    def low(self) -> float:
        return self.difference - Z_975 * self.se

    @property
    def high(self) -> float:
        return self.difference + Z_975 * self.se

    @property
    def mde(self) -> float:
        return MDE_FACTOR * self.se

    @property
    def mde_val(self) -> float:
        """The MDE with the seeds held fixed: what the val sample alone allows."""
        return MDE_FACTOR * self.se_val

    def to_dict(self) -> dict:
        return {**asdict(self), "se": self.se, "low": self.low, "high": self.high,
                "mde": self.mde, "mde_val": self.mde_val}


def seeded_difference(arm: NDArray, control: NDArray, clusters: Clusters,
                      n_resamples: int = N_RESAMPLES, seed: int = SEED) -> SeededDifference:
    """``arm [S, A]`` minus ``control [S, A]`` (row s: seed s's decoders, column: agent)."""
    arm, control = np.asarray(arm, np.float64), np.asarray(control, np.float64)
    if arm.ndim != 2 or arm.shape != control.shape:
        raise EvaluationError(f"arm {list(arm.shape)} and control {list(control.shape)} "
                              "must both be [seeds, agents]")
    diff = arm - control  # [S, A]
    boot = cluster_means(np.concatenate([diff.mean(axis=0)[:, None], diff.T], axis=1),
                         clusters, n_resamples, seed)  # [R, 1 + S]
    per_seed = diff.mean(axis=1)
    low, high = np.quantile(boot[:, 1:], [0.025, 0.975], axis=0)
    return SeededDifference(
        difference=float(diff.mean()), se_val=float(boot[:, 0].std(ddof=1)),
        seed_sd=float(per_seed.std(ddof=1)) if len(per_seed) > 1 else float("nan"),
        seeds=len(per_seed), agents=diff.shape[1], scenarios=clusters.count,
        design_effect=design_effect(diff.mean(axis=0), clusters, means=boot[:, 0]),
        per_seed=tuple(map(float, per_seed)), per_seed_low=tuple(map(float, low)),
        per_seed_high=tuple(map(float, high)))


def scenarios_needed(sd: float, design: float, agents_per_scenario: float, mde: float
                     ) -> int:
    """Scenarios for an 80%-power MDE of ``mde`` on a paired difference whose per-agent
    standard deviation is ``sd``, with ``agents_per_scenario`` agents each and clustering's
    ``design`` effect (the val term only: the seeds' spread is not reduced by more val)."""
    agents = (MDE_FACTOR * sd / mde) ** 2 * design
    return int(np.ceil(agents / agents_per_scenario))

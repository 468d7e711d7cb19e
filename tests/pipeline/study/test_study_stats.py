"""Cluster bootstrap, seeded differences and the power arithmetic of study v3."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.evaluate.errors import EvaluationError
from pipeline.study.stats import (
    MDE_FACTOR,
    Clusters,
    cluster_means,
    design_effect,
    scenarios_needed,
    seeded_difference,
)


def test_clusters_number_the_scenarios():
    clusters = Clusters.of(["b", "a", "b", "c"])
    assert clusters.count == 3
    assert clusters.index.tolist() == [1, 0, 1, 2]
    assert clusters.sizes().tolist() == [1, 2, 1]
    assert clusters.sums(np.array([[1.0], [2.0], [3.0], [4.0]]))[:, 0].tolist() == [2, 4, 4]


def test_cluster_means_draw_whole_scenarios():
    # Two scenarios of unequal size: every resample's mean is one of the three ratios a draw
    # of two whole scenarios can give, never a mix of agents across them.
    values = np.array([[0.0], [0.0], [0.0], [6.0]])
    clusters = Clusters.of(["a", "a", "a", "b"])
    means = cluster_means(values, clusters, n_resamples=400)[:, 0]
    assert set(np.round(means, 6)) <= {0.0, 1.5, 6.0}
    assert len(set(np.round(means, 6))) == 3
    again = cluster_means(values, clusters, n_resamples=400)[:, 0]
    assert np.array_equal(means, again)  # one seed, the same resamples


def test_design_effect_grows_with_identical_agents_in_a_scenario():
    rng = np.random.default_rng(0)
    per_scenario = rng.normal(size=400)
    independent = Clusters.of([str(i) for i in range(1600)])
    alike = Clusters.of([str(i // 4) for i in range(1600)])  # 4 identical agents a scenario
    values = np.repeat(per_scenario, 4)
    assert design_effect(rng.normal(size=1600), independent) == pytest.approx(1.0, abs=0.15)
    assert design_effect(values, alike) == pytest.approx(4.0, rel=0.15)


def test_seeded_difference_adds_the_seed_spread():
    rng = np.random.default_rng(1)
    ids = [str(i // 3) for i in range(3000)]
    clusters = Clusters.of(ids)
    noise = rng.normal(scale=0.5, size=3000)
    control = np.stack([noise] * 3)
    same = seeded_difference(control + 0.1, control, clusters, n_resamples=200)
    assert same.difference == pytest.approx(0.1)
    assert same.seed_sd == pytest.approx(0.0, abs=1e-12)
    assert same.se == pytest.approx(same.se_val)
    shifts = np.array([[0.0], [0.3], [0.6]])  # each seed's decoder a different offset
    spread = seeded_difference(control + shifts, control, clusters, n_resamples=200)
    assert spread.per_seed == pytest.approx((0.0, 0.3, 0.6))
    assert spread.seed_sd == pytest.approx(0.3)
    assert spread.se == pytest.approx(np.sqrt(spread.se_val ** 2 + 0.3 ** 2 / 3))
    assert spread.high - spread.difference == pytest.approx(1.959964 * spread.se)
    assert spread.mde == pytest.approx(MDE_FACTOR * spread.se)
    assert spread.mde > spread.mde_val


def test_one_seed_leaves_the_seed_term_out():
    clusters = Clusters.of(["a", "b", "c", "d"])
    one = seeded_difference(np.array([[1.0, 2.0, 3.0, 5.0]]), np.zeros((1, 4)), clusters,
                            n_resamples=100)
    assert np.isnan(one.seed_sd)
    assert one.se == one.se_val


def test_bad_shapes_are_refused():
    clusters = Clusters.of(["a", "b"])
    with pytest.raises(EvaluationError, match="must both be"):
        seeded_difference(np.zeros((2, 2)), np.zeros((3, 2)), clusters)
    with pytest.raises(EvaluationError, match="clustered agents"):
        cluster_means(np.zeros((3, 1)), clusters)


def test_scenarios_needed_is_the_power_formula():
    # (2.80 * 0.5 / 0.01)^2 = 19,600 agents at design effect 1; 2 agents a scenario.
    assert scenarios_needed(0.5, 1.0, 2.0, 0.01) == int(np.ceil((MDE_FACTOR * 50) ** 2 / 2))
    assert scenarios_needed(0.5, 2.0, 2.0, 0.01) == int(np.ceil((MDE_FACTOR * 50) ** 2))

"""The batched K-means of the trajectory-level baselines against scikit-learn's ``KMeans``.

Same data, same initial centres (``init=centres, n_init=1``), Lloyd iterations until no
assignment changes (``tol=0``): the same assignments and centres, agent by agent, plain and
probability-weighted.
"""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.cluster import KMeans

from pipeline.evaluate.baselines import _greedy_init, _lloyd

AGENTS, CANDIDATES, CLUSTERS = 40, 60, 6  # M*K = 10 frames x 6 modes -> 6 clusters


@pytest.mark.parametrize("weighted", [False, True])
def test_same_clusters_as_sklearn(weighted: bool) -> None:
    rng = np.random.default_rng(17)
    # Endpoints in a few loose groups, as a base's modes spread over its frames.
    groups = rng.normal(scale=20.0, size=(AGENTS, CLUSTERS, 2))
    points = (groups[:, rng.integers(0, CLUSTERS, CANDIDATES)]
              + rng.normal(scale=4.0, size=(AGENTS, CANDIDATES, 2)))
    weight = rng.dirichlet(np.ones(CANDIDATES), size=AGENTS) if weighted else np.ones(
        (AGENTS, CANDIDATES))
    init = _greedy_init(points, weight, CLUSTERS)
    assign, centres = _lloyd(points, weight, init, max_iter=300)
    for s in range(AGENTS):
        assert len(np.unique(assign[s])) == CLUSTERS  # no empty cluster (sklearn moves them)
        oracle = KMeans(CLUSTERS, init=init[s], n_init=1, max_iter=300, tol=0,
                        algorithm="lloyd").fit(points[s], sample_weight=weight[s])
        np.testing.assert_array_equal(assign[s], oracle.labels_)
        np.testing.assert_allclose(centres[s], oracle.cluster_centers_, rtol=0, atol=1e-9)

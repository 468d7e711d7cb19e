import numpy as np
import pytest

from pipeline.evaluate.baselines import (
    BASELINES,
    kmeans,
    nms,
    pooled_probabilities,
    top_k,
    weighted_kmeans,
)
from pipeline.evaluate.errors import EvaluationError

H = 5


def straight(end):
    """A trajectory [H, 2] from the origin to ``end``."""
    return np.linspace(0.0, 1.0, H)[:, None] * np.asarray(end, dtype=float)


def candidates(ends, logits):
    """Pool of M frames x K candidates from endpoints [M, K, 2] and logits [M, K]."""
    ends = np.asarray(ends, dtype=float)
    traj = np.stack([straight(e) for e in ends.reshape(-1, 2)]).reshape(*ends.shape[:2], H, 2)
    return traj, np.asarray(logits, dtype=float)


def test_pooled_probabilities_softmax_per_frame_then_pooled():
    logits = np.array([[0.0, 0.0], [np.log(3.0), 0.0]])
    p = pooled_probabilities(logits)
    np.testing.assert_allclose(p, [0.25, 0.25, 0.375, 0.125])
    # Shifting one frame's logits changes nothing: frames are normalised separately.
    np.testing.assert_allclose(pooled_probabilities(logits + [[100.0], [0.0]]), p)


def test_top_k_picks_the_most_probable_candidates():
    rng = np.random.default_rng(0)
    traj = rng.normal(size=(3, 4, H, 2))
    logits = rng.normal(size=(3, 4))
    out, prob = top_k(traj, logits, num_modes=5)
    p = pooled_probabilities(logits)
    best = np.argsort(-p)[:5]
    np.testing.assert_array_equal(out, traj.reshape(12, H, 2)[best])
    np.testing.assert_allclose(prob, p[best] / p[best].sum())
    assert prob.sum() == pytest.approx(1.0)


def test_nms_drops_near_duplicates_in_probability_order():
    # Two frames with the same logits: pooled order A, D, B, E, C, F (ties: earlier first).
    # A (0,0), B (1,0), C (30,0) | D (31,0), E (0,60), F (60,0). B is 1 m from A and C is 1 m
    # from D, so both are suppressed.
    ends = [[[0, 0], [1, 0], [30, 0]], [[31, 0], [0, 60], [60, 0]]]
    traj, logits = candidates(ends, [[5.0, 4.0, 3.0], [5.0, 4.0, 3.0]])
    out, prob = nms(traj, logits, num_modes=4)
    np.testing.assert_allclose(out[:, -1], [[0, 0], [31, 0], [0, 60], [60, 0]])
    p = pooled_probabilities(logits)[[0, 3, 4, 5]]
    np.testing.assert_allclose(prob, p / p.sum())
    # Top-k on the same pool keeps the near-duplicates instead.
    np.testing.assert_allclose(top_k(traj, logits, num_modes=4)[0][:, -1],
                               [[0, 0], [31, 0], [1, 0], [0, 60]])


def test_nms_fills_with_the_most_probable_suppressed_candidates():
    # Every endpoint within 2.5 m of the first: one survives, the rest fill by probability.
    ends = [[[0, 0], [0.5, 0], [1.0, 0]], [[1.5, 0], [0, 0.5], [0, 1.0]]]
    logits = [[6.0, 5.0, 1.0], [4.0, 3.0, 2.0]]
    traj, logits = candidates(ends, logits)
    out, prob = nms(traj, logits, num_modes=3)
    p = pooled_probabilities(logits)
    order = np.argsort(-p)[:3]
    np.testing.assert_allclose(out, traj.reshape(6, H, 2)[order])
    np.testing.assert_allclose(prob, p[order] / p[order].sum())
    # With a 0.1 m radius nothing is suppressed: the same as top-k.
    np.testing.assert_allclose(nms(traj, logits, num_modes=3, threshold=0.1)[0],
                               top_k(traj, logits, num_modes=3)[0])


def three_groups(rng):
    centres = np.array([[0.0, 0.0], [40.0, 0.0], [0.0, 40.0]])
    label = np.repeat(np.arange(3), 20)
    rng.shuffle(label)
    ends = centres[label] + rng.normal(scale=0.5, size=(60, 2))
    logits = rng.normal(size=(10, 6))
    traj, logits = candidates(ends.reshape(10, 6, 2), logits)
    return traj, logits, label


@pytest.mark.parametrize("weighted", [False, True])
def test_kmeans_recovers_three_obvious_clusters(weighted):
    traj, logits, label = three_groups(np.random.default_rng(1))
    flat = traj.reshape(60, H, 2)
    p = pooled_probabilities(logits)
    method = weighted_kmeans if weighted else kmeans
    out, prob = method(traj, logits, num_modes=3)
    found = set()
    for t, q in zip(out, prob, strict=True):
        g = int(np.argmin([np.linalg.norm(t[-1] - flat[label == c, -1].mean(0))
                           for c in range(3)]))
        found.add(g)
        w = p[label == g] if weighted else np.ones((label == g).sum())
        np.testing.assert_allclose(t, np.einsum("i,ihc->hc", w, flat[label == g]) / w.sum())
        assert q == pytest.approx(p[label == g].sum())
    assert found == {0, 1, 2}
    # Six clusters split the groups: every group still covered, its mass preserved.
    out, prob = method(traj, logits)
    group = [int(np.argmin(np.linalg.norm(flat[:, -1] - t[-1], axis=1))) for t in out]
    group = label[group]
    assert set(group) == {0, 1, 2}
    for g in range(3):
        assert prob[group == g].sum() == pytest.approx(p[label == g].sum())


def test_kmeans_with_identical_candidates_still_gives_six_modes():
    traj, logits = candidates(np.ones((10, 6, 2)) * 7.0, np.zeros((10, 6)))
    for method in (kmeans, weighted_kmeans):
        out, prob = method(traj, logits)
        assert out.shape == (6, H, 2)
        np.testing.assert_allclose(out, np.broadcast_to(traj[0, 0], out.shape))
        np.testing.assert_allclose(prob, [1, 0, 0, 0, 0, 0])


@pytest.mark.parametrize("name", list(BASELINES))
def test_batched_equals_per_agent_and_is_deterministic(name):
    rng = np.random.default_rng(2)
    traj = rng.normal(size=(4, 10, 6, H, 2)).cumsum(axis=-2)
    logits = rng.normal(size=(4, 10, 6))
    method = BASELINES[name]
    out, prob = method(traj.astype(np.float32), logits)
    assert out.shape == (4, 6, H, 2) and out.dtype == np.float64
    np.testing.assert_allclose(prob.sum(axis=1), 1.0)
    assert np.all(np.diff(prob, axis=1) <= 0)
    for i in range(4):
        one, p_one = method(traj[i], logits[i])
        np.testing.assert_allclose(one, out[i], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(p_one, prob[i], rtol=1e-6)
    again, prob_again = method(traj.astype(np.float32), logits)
    np.testing.assert_array_equal(again, out)
    np.testing.assert_array_equal(prob_again, prob)


@pytest.mark.parametrize("name", list(BASELINES))
def test_bad_inputs_raise(name):
    method = BASELINES[name]
    traj = np.zeros((10, 6, H, 2))
    with pytest.raises(EvaluationError, match="do not match"):
        method(traj, np.zeros((10, 5)))
    with pytest.raises(EvaluationError, match="cannot pick"):
        method(traj, np.zeros((10, 6)), num_modes=61)
    bad = traj.copy()
    bad[3, 2, 1, 0] = np.nan
    with pytest.raises(EvaluationError, match="not finite"):
        method(bad, np.zeros((10, 6)))

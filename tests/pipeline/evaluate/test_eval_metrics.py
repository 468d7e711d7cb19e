import numpy as np
import pytest
from av2.datasets.motion_forecasting.eval import metrics as av2m

from pipeline.evaluate.errors import EvaluationError
from pipeline.evaluate.metrics import METRICS, agent_metrics, kept_agents, summarise


def random_case(rng, s=40, k=6, h=60):
    gt = rng.normal(size=(s, h, 2)).cumsum(axis=1)
    traj = gt[:, None] + rng.normal(scale=1.5, size=(s, k, h, 2)).cumsum(axis=2) * 0.3
    logits = rng.normal(size=(s, k))
    prob = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
    return traj, prob, gt


def av2_direct(traj, prob, gt):
    """The metrics from av2's functions, one agent at a time, on its valid steps."""
    fde = av2m.compute_fde(traj, gt)
    ade = av2m.compute_ade(traj, gt)
    best, top = int(np.argmin(fde)), int(np.argmax(prob))
    return {"minADE6": ade[best], "minFDE6": fde[best],
            "MR6": float(av2m.compute_is_missed_prediction(traj, gt)[best]),
            "brier_minFDE6": av2m.compute_brier_fde(traj, gt, prob)[best],
            "minADE1": ade[top], "minFDE1": fde[top]}


def test_agrees_with_av2_on_fully_observed_futures():
    traj, prob, gt = random_case(np.random.default_rng(0))
    got = agent_metrics(traj.astype(np.float32), prob, gt)
    assert set(got) == set(METRICS)
    for i in range(len(gt)):
        want = av2_direct(traj[i].astype(np.float32).astype(np.float64), prob[i], gt[i])
        for name in METRICS:
            assert got[name][i] == pytest.approx(want[name], rel=1e-12, abs=1e-12), name
    # The constructed case has both hits and misses, so MR6 is exercised on both sides.
    assert 0 < got["MR6"].mean() < 1


def test_missing_steps_use_valid_steps_and_drop_empty_agents():
    rng = np.random.default_rng(1)
    traj, prob, gt = random_case(rng, s=30, h=50)
    mask = rng.random((30, 50)) > 0.3
    mask[3] = False  # dropped
    mask[4, 20:] = False  # final step is 19
    gt = np.where(mask[..., None], gt, np.nan)  # invalid steps may hold anything
    got = agent_metrics(traj, prob, gt, mask)
    kept = kept_agents(mask)
    assert kept.sum() == 29 and not kept[3]
    assert all(len(v) == 29 for v in got.values())
    for j, i in enumerate(np.flatnonzero(kept)):
        v = mask[i]
        want = av2_direct(traj[i][:, v], prob[i], gt[i][v])
        for name in METRICS:
            assert got[name][j] == pytest.approx(want[name], rel=1e-12), name
    j4 = int(np.flatnonzero(np.flatnonzero(kept) == 4)[0])
    fde19 = np.linalg.norm(traj[4, :, 19] - gt[4, 19], axis=-1)
    assert got["minFDE6"][j4] == pytest.approx(fde19.min())


def test_min_ade_is_the_ade_of_the_min_fde_mode():
    h = 10
    gt = np.zeros((1, h, 2))
    traj = np.zeros((1, 2, h, 2))
    traj[0, 0, :-1, 0] = 0.1  # small ADE, final error 3 m
    traj[0, 0, -1, 0] = 3.0
    traj[0, 1, :, 1] = 1.0  # ADE 1 m everywhere, final error 1 m
    got = agent_metrics(traj, np.array([[0.75, 0.25]]), gt)
    assert got["minFDE6"][0] == pytest.approx(1.0)
    assert got["minADE6"][0] == pytest.approx(1.0)  # not the 0.39 of mode 0
    assert got["MR6"][0] == 0.0
    assert got["brier_minFDE6"][0] == pytest.approx(1.0 + 0.75 ** 2)
    assert got["minFDE1"][0] == pytest.approx(3.0)
    assert got["minADE1"][0] == pytest.approx((0.1 * 9 + 3.0) / 10)
    assert summarise(got)["minADE6"] == pytest.approx(1.0)


def test_probabilities_are_renormalised():
    traj, prob, gt = random_case(np.random.default_rng(2), s=5)
    a = agent_metrics(traj, prob, gt)
    b = agent_metrics(traj, prob * 3.0, gt)
    np.testing.assert_allclose(a["brier_minFDE6"], b["brier_minFDE6"])


def test_bad_inputs_raise():
    traj, prob, gt = random_case(np.random.default_rng(3), s=4, h=8)
    with pytest.raises(EvaluationError, match="expected"):
        agent_metrics(traj[:, :, :7], prob, gt)
    with pytest.raises(EvaluationError, match="probabilities"):
        agent_metrics(traj, prob[:, :5], gt)
    bad = traj.copy()
    bad[1, 2, 3, 0] = np.nan
    with pytest.raises(EvaluationError, match="not finite"):
        agent_metrics(bad, prob, gt)
    with pytest.raises(EvaluationError, match="negative"):
        agent_metrics(traj, prob - 0.5, gt)
    nan_gt = gt.copy()
    nan_gt[0, 0] = np.nan
    with pytest.raises(EvaluationError, match="ground truth"):
        agent_metrics(traj, prob, nan_gt)

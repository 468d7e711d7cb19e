"""AV1 metrics against argoverse-api's ``get_displacement_errors_and_miss_rate``.

The fixture (``tests/fixtures/av1-metrics``, made by ``tools/av1_metrics_reference.py``)
holds the reference's outputs, over all sequences and per sequence, on seeded random cases
and hand-made edge cases (an FDE tie, a guess exactly at the threshold, zero / near-zero /
tied / unnormalised probabilities) for several max_guesses, horizons and thresholds.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.evaluate.av1_metrics import (
    AV1_METRICS,
    AV1_PROB_METRICS,
    av1_metrics,
    av1_sequence_metrics,
)
from pipeline.evaluate.errors import EvaluationError

FIXTURE = Path(__file__).resolve().parents[2] / "fixtures" / "av1-metrics"
EXPECTED = json.loads((FIXTURE / "expected.json").read_text())
RUNS = EXPECTED["runs"]


@pytest.fixture(scope="module")
def cases() -> dict[str, np.ndarray]:
    with np.load(FIXTURE / "cases.npz") as data:
        return {name: data[name] for name in data.files}


def inputs(cases, run):
    prob = None if run["probabilities"] is None else cases[run["probabilities"]]
    return (cases[f"{run['inputs']}_trajectories"], prob, cases[f"{run['inputs']}_gt"],
            run["max_guesses"], run["horizon"], run["miss_threshold"])


@pytest.mark.parametrize("run", RUNS, ids=[r["name"] for r in RUNS])
def test_matches_the_reference(cases, run):
    args = inputs(cases, run)
    per = av1_sequence_metrics(*args)
    means = av1_metrics(*args)
    names = AV1_METRICS if run["probabilities"] is None else AV1_PROB_METRICS
    assert tuple(per) == names and set(run["metrics"]) == set(names)
    for name in names:
        np.testing.assert_allclose(per[name], run["per_sequence"][name], rtol=0, atol=1e-6,
                                   err_msg=name)
        assert means[name] == pytest.approx(run["metrics"][name], rel=0, abs=1e-6), name


def test_fixture_exercises_the_edge_cases():
    """The fixture reaches what it is meant to: hits and misses, the 0.05 floor, pruning."""
    by_name = {r["name"]: r for r in RUNS}
    random6 = by_name["random/random_prob_clip/g6/h30/t2"]
    assert 0 < random6["metrics"]["MR"] < 1
    floor = -np.log(0.05)
    p_ade = np.subtract(random6["per_sequence"]["p-minADE"], random6["per_sequence"]["minADE"])
    assert np.isclose(p_ade, floor).sum() >= 10
    edge = by_name["edge/edge_prob/g6/h30/t2"]["per_sequence"]
    # 0: FDE tie, probabilities rank guess 3 (ADE 0.5) before guess 1 (ADE 1).
    assert edge["minFDE"][0] == 1.0 and edge["minADE"][0] == pytest.approx(0.5)
    assert by_name["edge/no-prob/g6/h30/t2"]["per_sequence"]["minADE"][0] == 1.0
    # 1: exactly 2 m is a hit; 2: 2 m + 1e-9 a miss.
    assert edge["minFDE"][1] == 2.0 and edge["MR"][1] == 0.0 and edge["MR"][2] == 1.0
    # 3: the ground truth with probability 0: ADE 0, floored -log.
    assert edge["p-minADE"][3] == pytest.approx(floor) and edge["brier-minADE"][3] == 1.0


def test_torch_and_float32_inputs(cases):
    run = next(r for r in RUNS if r["name"] == "random/random_prob_softmax/g6/h30/t2")
    traj, prob, gt, *rest = inputs(cases, run)
    want = av1_sequence_metrics(traj.astype(np.float32), prob, gt.astype(np.float32), *rest)
    got = av1_sequence_metrics(torch.from_numpy(traj).float().requires_grad_(),
                               torch.from_numpy(prob), torch.from_numpy(gt).float(), *rest)
    for name in AV1_PROB_METRICS:
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)


def test_only_the_first_guesses_count_without_probabilities():
    gt = np.zeros((1, 5, 2))
    traj = np.stack([np.full((5, 2), 3.0), np.zeros((5, 2))])[None]
    assert av1_metrics(traj, None, gt, 1, 5)["minFDE"] == pytest.approx(np.hypot(3, 3))
    assert av1_metrics(traj, None, gt, 2, 5)["minFDE"] == 0.0
    assert av1_metrics(traj, np.array([[0.2, 0.8]]), gt, 1, 5)["minFDE"] == 0.0


def good():
    rng = np.random.default_rng(0)
    return rng.normal(size=(3, 4, 6, 2)), np.full((3, 4), 0.25), rng.normal(size=(3, 6, 2))


@pytest.mark.parametrize("change, match", [
    (lambda t, p, g: (t[0], p, g), r"trajectories has shape \[4, 6, 2\]"),
    (lambda t, p, g: (np.concatenate([t, t[..., :1]], -1), p, g), "trajectories has shape"),
    (lambda t, p, g: (t[:0], p[:0], g[:0]), "no sequence"),
    (lambda t, p, g: (t[:, :0], p[:, :0], g), "no guess"),
    (lambda t, p, g: (t, p, g[:2]), r"ground truth has shape \[2, 6, 2\]"),
    (lambda t, p, g: (t, p, g[:, :5]), r"ground truth has shape \[3, 5, 2\]"),
    (lambda t, p, g: (t, p[:, :3], g), r"probabilities has shape \[3, 3\]"),
    (lambda t, p, g: (t, p[0], g), r"probabilities has shape \[4\]"),
    (lambda t, p, g: (t, -p, g), "negative"),
    (lambda t, p, g: (t, 0 * p, g), "all-zero"),
    (lambda t, p, g: (t, np.where(p > 0, np.nan, p), g), "probabilities is not finite"),
    (lambda t, p, g: (np.where(t > 1, np.inf, t), p, g), "trajectories .* not finite"),
    (lambda t, p, g: (t, p, np.where(g > 1, np.nan, g)), "ground truth .* not finite"),
])
def test_bad_arrays_raise(change, match):
    traj, prob, gt = change(*good())
    with pytest.raises(EvaluationError, match=match):
        av1_sequence_metrics(traj, prob, gt, 6, 6)


@pytest.mark.parametrize("max_guesses, horizon, match", [
    (6, 7, "horizon 7 is longer than the 6 steps"),
    (6, 0, "horizon must be a positive integer"),
    (6, -1, "horizon must be a positive integer"),
    (6, 2.0, "horizon must be a positive integer"),
    (0, 6, "max_guesses must be a positive integer"),
    (-2, 6, "max_guesses must be a positive integer"),
    (True, 6, "max_guesses must be a positive integer"),
    (1.5, 6, "max_guesses must be a positive integer"),
])
def test_bad_settings_raise(max_guesses, horizon, match):
    traj, prob, gt = good()
    for p in (prob, None):
        with pytest.raises(EvaluationError, match=match):
            av1_metrics(traj, p, gt, max_guesses, horizon)


def test_steps_past_the_horizon_are_not_read():
    traj, prob, gt = good()
    gt[:, 4:] = np.nan
    traj[:, :, 4:] = np.inf
    assert np.isfinite(list(av1_metrics(traj, prob, gt, 6, 4).values())).all()


def test_agent_metrics_are_the_reference_with_six_guesses_and_with_one(cases):
    """eval-val's per-agent interface on AV1: six guesses, and the most probable one."""
    from pipeline.evaluate.av1_metrics import av1_agent_metrics

    runs = {r["name"]: r["per_sequence"] for r in RUNS}
    six, one = (runs[f"random/random_prob_softmax/g{g}/h30/t2"] for g in (6, 1))
    got = av1_agent_metrics(cases["random_trajectories"], cases["random_prob_softmax"],
                            cases["random_gt"])
    for ours, theirs, run in (("minADE6", "minADE", six), ("minFDE6", "minFDE", six),
                              ("MR6", "MR", six), ("brier_minFDE6", "brier-minFDE", six),
                              ("minADE1", "minADE", one), ("minFDE1", "minFDE", one)):
        np.testing.assert_allclose(got[ours], run[theirs], rtol=1e-9, atol=1e-9, err_msg=ours)


def test_agent_metrics_drop_empty_agents_and_refuse_partial_ones(cases):
    from pipeline.evaluate.av1_metrics import av1_agent_metrics

    traj, prob, gt = (cases[k][:4] for k in ("random_trajectories", "random_prob_softmax",
                                              "random_gt"))
    mask = np.ones(gt.shape[:2], dtype=bool)
    mask[1] = False  # no ground truth at all: dropped
    got = av1_agent_metrics(traj, prob, gt, mask)
    assert len(got["minFDE6"]) == 3
    mask[2, 5] = False
    with pytest.raises(EvaluationError, match=r"1 agents lack ground truth .* \(first: row 2\)"):
        av1_agent_metrics(traj, prob, gt, mask)

import numpy as np
import pytest
from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

from model.variant import V40_70, V50_60
from pipeline.evaluate.errors import EvaluationError
from pipeline.evaluate.submission import agent_to_world, validate_submission, write_submission

# av2 0.3.6's from_parquet uses pandas' deprecated sort_values(inplace=...).
pytestmark = pytest.mark.filterwarnings("ignore:The inplace keyword")


def test_agent_to_world_rotates_then_translates():
    out = agent_to_world(np.array([[1.0, 0.0], [0.0, 2.0]], dtype=np.float32),
                         np.array([10.0, 5.0]), np.pi / 2)
    assert out.dtype == np.float64
    np.testing.assert_allclose(out, [[10.0, 6.0], [8.0, 5.0]], atol=1e-12)


def test_agent_to_world_batched_inverts_the_agent_frame():
    rng = np.random.default_rng(0)
    origin, heading = rng.normal(size=(4, 2)) * 100, rng.uniform(-np.pi, np.pi, 4)
    world = rng.normal(size=(4, 6, 60, 2)) * 50
    # The agent frame of qcnet-spec section 6: R(-heading) (p - origin).
    d = world - origin[:, None, None]
    c, s = np.cos(heading)[:, None, None], np.sin(heading)[:, None, None]
    local = np.stack([d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c], -1)
    np.testing.assert_allclose(agent_to_world(local, origin, heading), world, atol=1e-9)
    with pytest.raises(EvaluationError, match="do not match"):
        agent_to_world(local, origin[:3], heading)


def submission_case(s=3, seed=1):
    rng = np.random.default_rng(seed)
    traj = rng.normal(size=(s, 6, 60, 2)).cumsum(axis=2) + 1000.0
    logits = rng.normal(size=(s, 6))
    logits[0, 2] = logits[0, 4]  # a tie: av2's loading may reorder it
    prob = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
    ids = [f"scn-{i}" for i in range(s)]
    tracks = [f"track-{i}" for i in range(s)]
    return ids, tracks, traj, prob


def test_submission_round_trips_through_av2(tmp_path):
    ids, tracks, traj, prob = submission_case()
    path = write_submission(tmp_path / "sub" / "submission.parquet", V40_70, ids, tracks,
                            traj.astype(np.float32), prob.astype(np.float32))
    loaded = ChallengeSubmission.from_parquet(path).predictions
    assert sorted(loaded) == ids
    for i, sid in enumerate(ids):
        p, by_track = loaded[sid]
        assert list(by_track) == [tracks[i]]
        assert p.sum() == pytest.approx(1.0, abs=1e-12)
        got = by_track[tracks[i]]
        assert got.shape == (6, 60, 2)
        # Every submitted mode comes back with its probability.
        for k in range(6):
            match = np.abs(got - traj[i, k].astype(np.float32)).max(axis=(1, 2)) < 1e-9
            assert match.sum() == 1
            assert p[match][0] == pytest.approx(prob[i, k], rel=1e-6)


def test_validation_catches_a_different_file(tmp_path):
    ids, tracks, traj, prob = submission_case()
    path = tmp_path / "a.parquet"
    write_submission(path, V40_70, ids, tracks, traj, prob)
    other = tmp_path / "b.parquet"
    write_submission(other, V40_70, ids, tracks, traj + 0.5, prob)
    expected = ChallengeSubmission.from_parquet(path)
    validate_submission(path, expected)
    with pytest.raises(EvaluationError, match="round-trip"):
        validate_submission(other, expected)


def test_bad_submissions_raise(tmp_path):
    ids, tracks, traj, prob = submission_case()
    out = tmp_path / "x.parquet"
    with pytest.raises(EvaluationError, match="benchmark needs 60"):
        write_submission(out, V50_60, ids, tracks, traj[:, :, :50], prob)
    with pytest.raises(EvaluationError, match="trajectories"):
        write_submission(out, V40_70, ids, tracks, traj[:, :, :50], prob)
    with pytest.raises(EvaluationError, match="sum to 1"):
        write_submission(out, V40_70, ids, tracks, traj, prob * 2)
    bad = traj.copy()
    bad[0, 0, 0, 0] = np.inf
    with pytest.raises(EvaluationError, match="not finite"):
        write_submission(out, V40_70, ids, tracks, bad, prob)
    with pytest.raises(EvaluationError, match="repeat"):
        write_submission(out, V40_70, ["a", "a", "b"], tracks, traj, prob)
    with pytest.raises(EvaluationError, match="track ids"):
        write_submission(out, V40_70, ids, tracks[:2], traj, prob)
    assert not out.exists()

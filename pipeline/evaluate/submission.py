"""The official AV2 test-split submission, written with av2's ``ChallengeSubmission``.

Only a variant whose evaluation interval is the benchmark's full future (V40_70: 60 steps from
step 50) can submit. Trajectories are world-frame ``[6, 60, 2]`` per focal agent.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from av2.datasets.motion_forecasting.constants import AV2_SCENARIO_PRED_TIMESTEPS
from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from model.variant import Variant
from pipeline.evaluate.errors import (
    EvaluationError,
    check_finite,
    check_probabilities,
    check_shape,
)

#: Modes the leaderboard scores.
SUBMISSION_MODES = 6
#: How far a probability row may sum from 1 before it is rejected rather than renormalised.
PROB_ATOL = 1e-3


def agent_to_world(loc: NDArray, origin: NDArray, heading: NDArray | float
                   ) -> NDArray[np.float64]:
    """Agent-frame points to the world frame, in float64: ``world = origin + R(heading) loc``.

    ``heading`` has the batch shape ``B`` (a scalar for one agent), ``origin [*B, 2]`` and
    ``loc [*B, ..., H, 2]``; the frame is the one ``qcnet-spec.md`` section 6 targets use.
    """
    heading = np.asarray(heading, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    loc = np.asarray(loc, dtype=np.float64)
    b = heading.shape
    if origin.shape != (*b, 2) or loc.shape[:len(b)] != b or loc.ndim < len(b) + 2 \
            or loc.shape[-1] != 2:
        raise EvaluationError(f"loc {list(loc.shape)}, origin {list(origin.shape)} and heading "
                              f"{list(b)} do not match ([*B, ..., H, 2], [*B, 2], [*B])")
    pad = (1,) * (loc.ndim - len(b) - 1)
    cos = np.cos(heading).reshape(*b, *pad)
    sin = np.sin(heading).reshape(*b, *pad)
    x, y = loc[..., 0], loc[..., 1]
    return np.stack([x * cos - y * sin, x * sin + y * cos], axis=-1) + origin.reshape(
        *b, *pad, 2)


def build_submission(variant: Variant, scenario_ids: Sequence[str], track_ids: Sequence[str],
                     trajectories: NDArray, probabilities: NDArray) -> ChallengeSubmission:
    """``trajectories [S, 6, 60, 2]`` (world frame) and ``probabilities [S, 6]`` (summing to
    1 within :data:`PROB_ATOL`; renormalised exactly) for each scenario's focal track. Modes
    are stored by probability, highest first, the order av2 reads them back in."""
    if variant.eval_steps != AV2_SCENARIO_PRED_TIMESTEPS:
        raise EvaluationError(f"variant {variant.name} evaluates {variant.eval_steps} steps; "
                              f"the benchmark needs {AV2_SCENARIO_PRED_TIMESTEPS}")
    s = len(scenario_ids)
    check_shape("trajectories", trajectories, (s, SUBMISSION_MODES, AV2_SCENARIO_PRED_TIMESTEPS,
                                               2))
    check_shape("probabilities", probabilities, (s, SUBMISSION_MODES))
    if len(track_ids) != s:
        raise EvaluationError(f"{len(track_ids)} track ids for {s} scenarios")
    if len(set(scenario_ids)) != s:
        raise EvaluationError("scenario ids repeat: one focal track per scenario")
    traj = np.asarray(trajectories, dtype=np.float64)
    prob = np.asarray(probabilities, dtype=np.float64)
    check_finite("trajectories", traj)
    check_probabilities("probabilities", prob, atol=PROB_ATOL)
    prob = prob / prob.sum(axis=1, keepdims=True)
    order = np.argsort(-prob, axis=1, kind="stable")
    traj = np.take_along_axis(traj, order[:, :, None, None], axis=1)
    prob = np.take_along_axis(prob, order, axis=1)
    predictions = {str(sid): (prob[i], {str(tid): traj[i]})
                   for i, (sid, tid) in enumerate(zip(scenario_ids, track_ids, strict=True))}
    try:
        return ChallengeSubmission(predictions)
    except ValueError as error:  # av2's own checks, in case they are stricter than ours
        raise EvaluationError(f"av2 rejected the submission: {error}") from error


def write_submission(path: str | Path, variant: Variant, scenario_ids: Sequence[str],
                     track_ids: Sequence[str], trajectories: NDArray, probabilities: NDArray,
                     atol: float = 1e-6) -> Path:
    """Build, write (parquet) and validate the submission; returns the path."""
    submission = build_submission(variant, scenario_ids, track_ids, trajectories, probabilities)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    submission.to_parquet(path)
    validate_submission(path, submission, atol=atol)
    return path


def validate_submission(path: str | Path, expected: ChallengeSubmission, atol: float = 1e-6
                        ) -> None:
    """Load ``path`` with ``ChallengeSubmission.from_parquet`` and check it holds exactly
    ``expected``: the same scenarios and tracks, and per track the same (probability,
    trajectory) pairs. Pairs are matched one-to-one rather than by position because av2 sorts
    rows by probability on loading, which may reorder ties."""
    with warnings.catch_warnings():
        # av2 0.3.6 sorts with pandas' deprecated ``inplace=``; it still works, so keep quiet.
        warnings.filterwarnings("ignore", message="The inplace keyword", category=Warning)
        loaded = ChallengeSubmission.from_parquet(Path(path)).predictions
    want = expected.predictions
    if set(loaded) != set(want):
        raise EvaluationError(f"{path}: {len(set(want) - set(loaded))} scenarios missing, "
                              f"{len(set(loaded) - set(want))} unexpected")
    for sid, (prob, tracks) in want.items():
        got_prob, got_tracks = loaded[sid]
        if set(got_tracks) != set(tracks):
            raise EvaluationError(f"{path}: scenario {sid} has tracks {sorted(got_tracks)}, "
                                  f"expected {sorted(tracks)}")
        if not np.isclose(got_prob.sum(), 1.0):
            raise EvaluationError(f"{path}: scenario {sid} probabilities sum to "
                                  f"{got_prob.sum()}")
        for tid, traj in tracks.items():
            got = got_tracks[tid]
            if got.shape != traj.shape:
                raise EvaluationError(f"{path}: {sid}/{tid} has shape {got.shape}, expected "
                                      f"{traj.shape}")
            cost = np.abs(got[:, None] - traj[None]).max(axis=(2, 3)) + np.abs(
                got_prob[:, None] - prob[None])
            rows, cols = linear_sum_assignment(cost)
            if cost[rows, cols].max() > atol:
                raise EvaluationError(f"{path}: {sid}/{tid} does not round-trip (worst "
                                      f"mismatch {cost[rows, cols].max():.3g})")

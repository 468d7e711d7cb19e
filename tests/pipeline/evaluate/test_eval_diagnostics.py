"""Headroom and diagnostics of eval-val: the oracle, each frame alone, diversity, constant
velocity and the cross-attention gains."""

import numpy as np
import pytest
import torch

from model.aggregation.decoder import AggregationDecoder
from model.qcnet.config import QCNetConfig
from model.variant import V50_60
from pipeline.evaluate.diagnostics import (
    base_coverage,
    consistency,
    consistency_across,
    constant_velocity,
    diagnose,
    diversity,
    gains,
    missing_behaviours,
    oracle,
    per_frame,
)
from pipeline.evaluate.report import diagnostics_markdown

M, K, H = V50_60.num_frames, V50_60.num_modes, V50_60.eval_steps


def case(s=12, seed=0):
    """Frame m's modes lie 1 + m metres (at every step) off a straight-line ground truth,
    except that one mode of the oldest frame is exact."""
    rng = np.random.default_rng(seed)
    gt = np.cumsum(np.ones((s, H, 2)), axis=1)
    offset = np.zeros((s, M, K, 1, 2))
    offset[..., 0] = 1.0 + np.arange(M)[None, :, None, None]
    offset[:, 0, 0] = 0.0
    traj = gt[:, None, None] + offset
    return traj, rng.normal(size=(s, M, K)), gt, np.ones((s, H), dtype=bool)


def test_oracle_is_the_best_of_all_candidates_and_bounds_the_latest_frame():
    traj, logits, gt, mask = case()
    got = oracle(traj, gt, mask)
    assert got["pool"] == M * K
    assert got[f"minFDE{M * K}"] == pytest.approx(0.0)
    assert got[f"MR{M * K}"] == 0.0
    frames = per_frame(V50_60, traj, logits, gt, mask)
    assert [f["frame"] for f in frames] == [f"t-{i}" for i in range(M - 1, 0, -1)] + ["t"]
    assert [f["step"] for f in frames] == list(V50_60.frame_steps)
    assert frames[0]["minFDE6"] == pytest.approx(0.0)
    np.testing.assert_allclose([f["minFDE6"] for f in frames[1:]], 1.0 + np.arange(1, M))
    assert frames[-1]["MR6"] == 1.0


def test_diversity_measures_endpoint_distance_to_the_latest_frame():
    traj, _, _, _ = case()
    got = diversity(traj, np.ones(len(traj), dtype=bool))
    assert got[-1] == pytest.approx(0.0)
    # Frame m's endpoints are (M - 1 - m) metres from the latest frame's (mode 0 of frame 0:
    # M metres), averaged over its K modes.
    expected = [float(M - 1 - m) for m in range(M)]
    expected[0] = ((K - 1) * (M - 1) + M) / K
    np.testing.assert_allclose(got, expected)


def test_constant_velocity_rotates_into_the_agent_frame():
    s = 3
    heading = np.array([0.0, np.pi / 2, np.pi])
    step = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])  # 1 m per step along each heading
    last = np.array([[5.0, 5.0], [2.0, 3.0], [0.0, 0.0]])
    ahead = np.arange(V50_60.num_future_steps)[V50_60.horizon_slice(V50_60.latest_step)] + 1
    gt = np.stack([ahead, np.zeros(H)], axis=-1)[None].repeat(s, 0)  # straight ahead, local
    got = constant_velocity(V50_60, last, last - step, heading, np.ones(s, dtype=bool), gt,
                            np.ones((s, H), dtype=bool))
    assert got["minFDE6"] == pytest.approx(0.0, abs=1e-9) and got["MR6"] == 0.0
    standing = constant_velocity(V50_60, last, last - step, heading, np.zeros(s, dtype=bool),
                                 gt, np.ones((s, H), dtype=bool))
    assert standing["minFDE6"] == pytest.approx(ahead[-1])


def test_gains_read_the_cross_attention_post_norms():
    config = QCNetConfig.for_variant(V50_60, "small")
    horizon = V50_60.horizon_slice(V50_60.latest_step)
    assert gains(AggregationDecoder(config, "add", horizon)) is None
    decoder = AggregationDecoder(config, "cross_attn", horizon)
    assert set(gains(decoder).values()) == {0.0}  # zero-initialised
    with torch.no_grad():
        decoder.agg_attn_layer.attn_postnorm.weight.fill_(0.5)
    assert gains(decoder)["attn_postnorm.weight"] == pytest.approx(0.5)


def test_diagnose_and_its_markdown():
    traj, logits, gt, mask = case()
    s = len(gt)
    arrays = {"traj": traj, "pi": logits, "gt": gt, "gt_mask": mask,
              "origin": np.zeros((s, 2)), "previous": np.zeros((s, 2)),
              "previous_valid": np.ones(s, dtype=bool), "heading": np.zeros(s)}
    got = diagnose(V50_60, arrays, {})
    assert got["latest_frame"]["minFDE6"] == pytest.approx(float(M))
    assert got["oracle"][f"minFDE{M * K}"] == pytest.approx(0.0)
    assert got["gains"] == {}
    md = "\n".join(diagnostics_markdown(got))
    assert "oracle: best of all 60 frame candidates" in md
    assert "**collapsed**" in md  # the latest frame's 6 modes coincide
    assert "Missing behaviours:" in md
    assert f"at most {float(M):.3f} m of minFDE" in md


def test_missing_frames_are_not_candidates():
    traj, logits, gt, mask = case()
    frame_mask = np.ones(traj.shape[:2], dtype=bool)
    frame_mask[:, 0] = False  # the exact mode's frame is missing (the cache holds zeros)
    traj[:, 0] = 0.0
    assert oracle(traj, gt, mask, frame_mask)[f"minFDE{M * K}"] == pytest.approx(2.0)
    frames = per_frame(V50_60, traj, logits, gt, mask, frame_mask)
    assert frames[0]["agents"] == 0 and np.isnan(frames[0]["minFDE6"])
    assert frames[1]["agents"] == len(gt) and frames[1]["minFDE6"] == pytest.approx(2.0)
    gaps = diversity(traj, np.ones(len(gt), dtype=bool), frame_mask)
    assert np.isnan(gaps[0]) and gaps[1] == pytest.approx(M - 2.0)


def test_base_coverage_flags_coinciding_modes_and_not_spread_ones():
    traj, logits, gt, mask = case()
    collapsed = base_coverage(traj, logits, gt, mask)  # the latest frame's modes coincide
    assert collapsed["spread_m"] == pytest.approx(0.0)
    assert collapsed["win_shares"] == [1.0] + [0.0] * (K - 1)  # ties go to the first mode
    assert collapsed["collapsed"] and collapsed["effective_modes"] == pytest.approx(1.0)
    # Fan the latest frame's modes out sideways, each agent's future on a different one.
    spread = traj.copy()
    side = np.arange(K) - 2.0
    spread[:, -1, :, :, 0] = gt[:, None, :, 0]
    spread[:, -1, :, :, 1] = gt[:, None, :, 1] + side[None, :, None]
    for agent in range(len(gt)):
        gt[agent, :, 1] += side[agent % K]
    got = base_coverage(spread, logits, gt, mask)
    assert got["minFDE6"] == pytest.approx(0.0) and got["minFDE1"] > 1.0
    assert got["win_shares"] == [pytest.approx(2 / 12)] * K
    assert got["effective_modes"] == pytest.approx(K)
    assert not got["collapsed"]


def test_missing_behaviours_count_hits_lost_at_t_and_their_recovery():
    s = 8
    gt = np.cumsum(np.ones((s, H, 2)), axis=1)
    traj = np.repeat(gt[:, None, None], M, 1).repeat(K, 2)  # every frame exact
    traj[:4, -1] += 5.0  # the latest frame misses the first four agents
    logits = np.zeros((s, M, K))
    mask = np.ones((s, H), dtype=bool)
    learned = gt[:, None].repeat(K, 1).copy()
    learned[:1] += 5.0  # the learned row hits three of those four
    got = missing_behaviours(traj, logits, gt, mask, {"learned_add": (learned, np.zeros((s, K)))})
    assert (got["agents"], got["hit_then_missed"]) == (8, 4)
    assert got["rate"] == pytest.approx(0.5)
    assert got["recovered"]["learned_add"] == pytest.approx(0.75)
    frame_mask = np.ones((s, M), dtype=bool)
    frame_mask[:2, -2] = False  # not predicted at t-1: not counted
    assert missing_behaviours(traj, logits, gt, mask, {}, frame_mask)["hit_then_missed"] == 2
    # The most likely trajectories of t-1 and t lie 5 * sqrt(2) m apart for half the agents.
    assert consistency(traj, logits, mask) == pytest.approx(0.5 * 5 * np.sqrt(2))


def test_consistency_across_caches_compares_in_the_world_frame():
    """The same world trajectory seen from two agent frames (one step apart, turned by 90
    degrees) is perfectly consistent; shifting the earlier one by 3 m costs 3 m."""
    s = 4
    world = np.cumsum(np.ones((s, H, 2)), axis=1)
    origins = (np.zeros((s, 2)), np.ones((s, 2)))  # (t-1, t)
    headings = (np.zeros(s), np.full(s, np.pi / 2))
    rot = np.array([[0.0, 1.0], [-1.0, 0.0]])  # world -> the frame turned by 90 degrees
    now = ((world - origins[1][:, None]) @ rot.T)[:, None].repeat(K, 1)
    before = world[:, None].repeat(K, 1)
    pi = np.zeros((s, K))
    frames = tuple(zip(origins, headings, strict=True))
    keep = np.ones(s, dtype=bool)
    assert consistency_across((now, pi), (before, pi), frames, keep) == pytest.approx(0, abs=1e-9)
    shifted = before.copy()
    shifted[..., 0] += 3.0
    assert consistency_across((now, pi), (shifted, pi), frames, keep) == pytest.approx(3.0)
    assert np.isnan(consistency_across((now, pi), (before, pi), frames, ~keep))

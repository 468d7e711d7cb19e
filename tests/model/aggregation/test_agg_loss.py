"""The base's loss on cached ground truth over the evaluation horizon."""

from __future__ import annotations

import torch

from model.aggregation.losses import aggregation_loss
from model.qcnet.losses import agent_frame_targets, qcnet_loss


def test_equals_the_base_loss_on_its_own_batch(base, frames):
    """On a shard batch, ground truth in the agents' frames gives the base's loss exactly."""
    latest = frames[-1]
    t = base.config.num_historical_steps
    with torch.no_grad():
        out = base(latest)
    target, mask = agent_frame_targets(latest, t), latest["agent__predict_mask"][:, t:]
    ours = aggregation_loss(out, target, mask)
    ref = qcnet_loss(out, latest, base.config)
    for key in ref:
        torch.testing.assert_close(ours[key], ref[key], rtol=0, atol=0)


def test_steps_without_ground_truth_are_masked(make_decoder, cache_batch):
    with torch.no_grad():
        out = make_decoder("add")(cache_batch)
    gt, mask = cache_batch.gt, cache_batch.gt_mask.clone()
    mask[::2, -10:] = False  # some targets lose their last steps (and the mixture term)
    assert (~mask).any() and mask.any()
    loss = aggregation_loss(out, gt, mask)
    for junk in (float("nan"), 1e6):
        moved = torch.where(mask[..., None], gt, junk)
        again = aggregation_loss(out, moved, mask)
        for key in loss:
            assert torch.equal(again[key], loss[key]), key
    # ...while a step with ground truth does count.
    shifted = gt.clone()
    shifted[mask] += 1.0
    assert not torch.equal(aggregation_loss(out, shifted, mask)["total"], loss["total"])


def test_gradients_do_not_reach_masked_steps(make_decoder, cache_batch):
    decoder = make_decoder("mean")
    out = decoder(cache_batch)
    out["loc_refine"].retain_grad()
    mask = cache_batch.gt_mask.clone()
    mask[:, 20:] = False
    aggregation_loss(out, cache_batch.gt, mask)["total"].backward()
    grad = out["loc_refine"].grad
    assert grad[:, :, 20:].abs().sum() == 0
    assert grad[:, :, :20].abs().sum() > 0

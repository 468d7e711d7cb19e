"""The authors' way to get the M frames' mode queries: the frozen base run on every frame.

``assemble`` runs the base on the M windows of a set of scenarios and lays the results out as
a ``CacheBatch``, what the query cache hands the aggregation decoder (same targets, frames,
horizon and frames of reference as ``pipeline.cache.writer``, without its pruning of far
neighbours and polygons). The benchmark times it as the on-the-fly side, and the tests build
their cache batches with it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch
from torch import Tensor

from model.aggregation.batch import CacheBatch
from model.metrics import to_agent_frame
from model.qcnet.batch import collate
from model.qcnet.losses import agent_frame_targets
from model.qcnet.modules.decoder import DecoderInputs
from model.qcnet.network import QCNet
from model.variant import Variant
from pipeline.cache.writer import TARGET_CATEGORIES
from pipeline.shards.scenario import ScenarioRecord
from pipeline.shards.windows import cut_window


def frame_batches(records: Sequence[ScenarioRecord], variant: Variant) -> list[dict]:
    """The M collated batches (oldest frame first) of the scenarios' windows."""
    t, f = variant.num_historical_steps, variant.num_future_steps
    return [collate([cut_window(r, t, f, c) for r in records]) for c in variant.frame_steps]


def _from_agent_frame(local: Tensor, origin: Tensor, heading: Tensor) -> Tensor:
    """Inverse of ``to_agent_frame``: [A, ..., 2] in frames (origin [A, 2], heading [A])."""
    shape = (-1,) + (1,) * (local.dim() - 2)
    cos, sin = heading.cos().view(shape), heading.sin().view(shape)
    x, y = local[..., 0], local[..., 1]
    return torch.stack([x * cos - y * sin, x * sin + y * cos], dim=-1) + origin.view(
        *shape, 2)


@torch.no_grad()
def assemble(base: QCNet, frames: Sequence[dict], variant: Variant, scenario_ids: Sequence[str],
             categories: Sequence[int] | None = TARGET_CATEGORIES["scored"]) -> CacheBatch:
    """Run the frozen ``base`` on the M frame batches and lay the result out as a cache batch.

    The samples are the latest frame's agents of ``categories`` (None: all; default: the
    cache's training samples) with ground truth over the evaluation interval, in batch order.
    ``scenario_ids`` names the batches' scenes.
    """
    if base.training:
        raise ValueError("assemble runs the frozen base: put it in eval mode (dropout off)")
    cfg = base.config
    t = cfg.num_historical_steps
    outs = [base(batch) for batch in frames]
    latest, out = frames[-1], outs[-1]
    horizon = variant.horizon_slice(variant.latest_step)
    gt_mask = latest["agent__predict_mask"][:, t:][:, horizon]
    wanted = gt_mask.any(dim=1)
    if categories is not None:
        wanted &= torch.isin(latest["agent__category"],
                             torch.tensor(categories, dtype=torch.uint8, device=wanted.device))
    rows = wanted.nonzero().view(-1)
    dev = rows.device
    full = DecoderInputs.from_scene(latest, out, cfg)
    inputs = dataclasses.replace(
        full,
        x_hist=full.x_hist[rows], pos_hist=full.pos_hist[rows], head_hist=full.head_hist[rows],
        mask_hist=full.mask_hist[rows], mask_dst=full.mask_dst[rows],
        batch_target=full.batch_target[rows], target_nbr=rows,
    )
    origin, heading = inputs.pos_hist[:, -1], inputs.head_hist[:, -1]
    # One host copy for all rows: ``int()`` per row is a GPU sync per row.
    keys = [(s, latest["agent__id"][r]) for s, r in zip(
        latest["agent__batch"][rows].tolist(), rows.tolist(), strict=True)]

    b, m, k = len(rows), len(frames), cfg.num_modes
    steps = variant.eval_steps
    queries = torch.zeros(b, m, k, cfg.hidden_dim, device=dev)
    frame_mask = torch.zeros(b, m, dtype=torch.bool, device=dev)
    traj = torch.zeros(b, m, k, steps, 2, device=dev)
    pi = torch.zeros(b, m, k, device=dev)
    for f_idx, (batch, o, step) in enumerate(zip(frames, outs, variant.frame_steps, strict=True)):
        index = {(int(s), a): i for i, (s, a) in enumerate(
            zip(batch["agent__batch"].tolist(), batch["agent__id"], strict=True))}
        found = [(j, index[key]) for j, key in enumerate(keys) if key in index]
        js = torch.tensor([j for j, _ in found], dtype=torch.long, device=dev)
        src = torch.tensor([i for _, i in found], dtype=torch.long, device=dev)
        predicted = batch["agent__predict_mask"][src].any(dim=1)
        js, src = js[predicted], src[predicted]
        frame_mask[js, f_idx] = True
        queries[js, f_idx] = o["mode_queries"][src]
        pi[js, f_idx] = o["pi"][src]
        world = _from_agent_frame(o["loc_refine"][src][:, :, variant.horizon_slice(step)],
                                  batch["agent__position"][src, t - 1, :2],
                                  batch["agent__heading"][src, t - 1])
        traj[js, f_idx] = to_agent_frame(world.flatten(1, 2), origin[js], heading[js]).view(
            -1, k, steps, 2)
    return CacheBatch(
        inputs=inputs, mode_queries=queries, frame_mask=frame_mask, traj=traj, pi=pi,
        gt=agent_frame_targets(latest, t)[rows][:, horizon], gt_mask=gt_mask[rows],
        category=latest["agent__category"][rows], scenario_id=[
            scenario_ids[s] for s, _ in keys], track_id=[a for _, a in keys],
    )

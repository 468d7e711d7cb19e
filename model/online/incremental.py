"""Incremental agent encoding: the newest step's agent features from cached earlier steps.

In the agent encoder (spec 4) an agent-step's output of layer ``l`` depends on

- the layer-``l`` inputs of the same agent at up to ``time_span`` earlier steps (temporal
  attention, whose keys and values are ``to_k``/``to_v`` of the pre-normed input),
- the polygons (``x_pl``, fixed per map) and the other agents at the same step.

So encoding a new step needs, per layer, only the cached keys and values of the previous
``time_span`` steps; every other input is of the new step. ``encode_step`` computes the new
step for all agents observed there and returns what to cache for later steps.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from model.geometry import angle_between, norm2d, unit_vector
from model.qcnet.batch import to_device
from model.qcnet.graph import MAX_NEIGHBORS, radius_graph, radius_search
from model.qcnet.layers import FourierEmbedding
from model.qcnet.layers.attention_layer import AttentionLayer, SrcKV
from model.qcnet.modules.agent_encoder import AgentEncoder
from model.qcnet.modules.map_encoder import relative_pose
from model.qcnet.network import QCNet

MAP_KEYS: tuple[str, ...] = (
    "map_polygon__position", "map_polygon__orientation", "map_polygon__type",
    "map_polygon__is_intersection", "map_point__position", "map_point__orientation",
    "map_point__magnitude", "map_point__type", "map_point__side",
    "map_point__to__map_polygon__edge_index", "map_polygon__to__map_polygon__edge_index",
    "map_polygon__to__map_polygon__type",
)


#: Where sentinel nodes sit: far from any real coordinate (AV2 cities span about 1e4 m), so
#: they share no edge with a real node, yet float32-exact to 0.0625 m. The base's embeddings
#: reject empty edge sets, which real frames produce (a stream's first frame has no valid
#: history step, a lone agent no neighbour); sentinels keep every edge set non-empty without
#: changing any real node's output.
SENTINEL_XY: float = 1.0e6


def map_batch(features: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """One scene's map arrays (``ScenarioRecord.map_features`` keys) -> a one-scene batch.

    The batch has one extra polygon, the last: a sentinel at ``SENTINEL_XY``.
    """
    missing = [k for k in MAP_KEYS if k not in features]
    if missing:
        raise ValueError(f"map features lack {missing}")
    batch: dict[str, Any] = {k: torch.as_tensor(np.asarray(features[k])) for k in MAP_KEYS}
    for key in ("map_polygon__position", "map_point__position"):
        if not torch.isfinite(batch[key]).all():
            raise ValueError(f"map feature {key} holds non-finite values")
    # A sentinel polygon (no points, no edges to the real map) keeps the encoders' edge sets
    # non-empty next to the sentinel agents (see ``SENTINEL_XY``).
    sentinel = {"map_polygon__position": torch.tensor([[SENTINEL_XY, SENTINEL_XY, 0.0]]),
                "map_polygon__orientation": torch.zeros(1),
                "map_polygon__type": torch.zeros(1, dtype=torch.uint8),
                "map_polygon__is_intersection": torch.full((1,), 2, dtype=torch.uint8)}
    for key, row in sentinel.items():
        batch[key] = torch.cat([batch[key], row.to(batch[key].dtype)])
    for node in ("map_polygon", "map_point"):
        count = batch[f"{node}__position"].shape[0]
        batch[f"{node}__batch"] = torch.zeros(count, dtype=torch.long)
    batch["num_scenes"] = 1
    return batch


@dataclass
class MapContext:
    """A map encoded once: its batch tensors, ``x_pl`` [P, H] and the pl2a layers' keys."""

    batch: dict[str, Any]
    x_pl: Tensor  # [P, H]
    pl2a_kv: list[SrcKV]  # per agent-encoder layer, keys/values of LN(x_pl)

    @property
    def pos_pl(self) -> Tensor:
        return self.batch["map_polygon__position"][:, :2]

    @property
    def orient_pl(self) -> Tensor:
        return self.batch["map_polygon__orientation"]


@torch.no_grad()
def encode_map(base: QCNet, features: Mapping[str, np.ndarray],
               device: torch.device | str = "cpu") -> MapContext:
    """Run the map encoder once on ``device`` and project its output for every pl2a layer."""
    batch = to_device(map_batch(features), device)
    x_pl = base.encoder.map_encoder(batch)
    kv = [layer.project_src(x_pl) for layer in base.encoder.agent_encoder.pl2a_attn_layers]
    return MapContext(batch, x_pl, kv)


@dataclass
class StepInputs:
    """The O agents observed at the new step, and their last ``span`` steps (lag 1 first).

    Unobserved steps hold zeros, as the reference's padding does.
    """

    pos: Tensor  # [O, 2] city position at the new step
    head: Tensor  # [O]
    vel: Tensor  # [O, 2]
    pos_prev: Tensor  # [O, 2] position at the step before (zero if unobserved there)
    valid: Tensor  # [O] observed at the new step and at the one before
    agent_type: Tensor  # [O] long
    pos_hist: Tensor  # [O, span, 2] positions at lags 1..span
    head_hist: Tensor  # [O, span]
    valid_hist: Tensor  # [O, span]
    kv_hist: list[SrcKV]  # per layer, [O, span, heads, head_dim] cached keys and values


def embed(emb: FourierEmbedding, feats: Tensor, categorical: list[Tensor] | None = None
          ) -> Tensor:
    """``emb(feats, categorical)`` [N, H], also for N = 0 (an empty edge set)."""
    if feats.shape[0] == 0:
        return feats.new_zeros(0, emb.to_out[-1].out_features)
    return emb(feats, categorical)


def attend(layer: AttentionLayer, src: SrcKV, x_dst: Tensor, edge_index: Tensor,
           r: Tensor | None) -> Tensor:
    """``layer`` updating destinations [N, H] from already-projected sources.

    For a non-bipartite layer this is its update of a subset of its nodes whose sources are
    given as cached keys and values: the destination pre-norm is the shared one, so this
    equals the full layer's output at those nodes.
    """
    dst = layer.attn_prenorm_x_dst(x_dst)
    x = x_dst + layer.attn_postnorm(layer._attn_block(src, dst, edge_index, r))
    return x + layer.ff_postnorm(layer.ff_mlp(layer.ff_prenorm(x)))


@torch.no_grad()
def encode_step(encoder: AgentEncoder, ctx: MapContext, step: StepInputs
                ) -> tuple[Tensor, list[SrcKV]]:
    """The agent encoder at one new step -> (x_a [O, H], per-layer keys/values to cache).

    Equal to the full encoder's output at that step whenever the full window's inputs agree
    with the cached ones (see the module docstring).
    """
    cfg = encoder.config
    num = step.pos.shape[0]
    span = step.pos_hist.shape[1]
    head_vec = unit_vector(step.head)
    motion = step.pos - step.pos_prev
    feats = torch.stack([norm2d(motion), angle_between(head_vec, motion), norm2d(step.vel),
                         angle_between(head_vec, step.vel)], dim=-1)
    x = embed(encoder.x_a_emb, feats, [encoder.type_a_emb(step.agent_type)])  # [O, H]

    ok = step.valid.unsqueeze(1) & step.valid_hist
    a, c = ok.nonzero(as_tuple=True)
    edge_index_t = torch.stack([a * span + c, a])
    r_t = torch.cat([
        relative_pose(step.pos_hist[a, c], step.head_hist[a, c], step.pos[a], step.head[a]),
        (-(c + 1)).to(step.pos.dtype).unsqueeze(-1),
    ], dim=-1)
    r_t = embed(encoder.r_t_emb, r_t)

    zeros_a = torch.zeros(num, dtype=torch.long, device=step.pos.device)
    pos_pl, orient_pl = ctx.pos_pl, ctx.orient_pl
    agent, pl = radius_search(pos_pl, ctx.batch["map_polygon__batch"], step.pos, zeros_a, 1,
                              cfg.pl2a_radius, MAX_NEIGHBORS)
    keep = step.valid[agent]
    edge_index_pl2a = torch.stack([pl[keep], agent[keep]])
    j, i = edge_index_pl2a
    r_pl2a = embed(encoder.r_pl2a_emb,
                   relative_pose(pos_pl[j], orient_pl[j], step.pos[i], step.head[i]))

    edge_index_a2a = radius_graph(step.pos, zeros_a, 1, cfg.a2a_radius, MAX_NEIGHBORS)
    both = step.valid[edge_index_a2a[0]] & step.valid[edge_index_a2a[1]]
    edge_index_a2a = edge_index_a2a[:, both]
    j, i = edge_index_a2a
    r_a2a = embed(encoder.r_a2a_emb,
                  relative_pose(step.pos[j], step.head[j], step.pos[i], step.head[i]))

    new_kv = []
    for l_idx, (t_attn, pl2a_attn, a2a_attn) in enumerate(zip(
            encoder.t_attn_layers, encoder.pl2a_attn_layers, encoder.a2a_attn_layers,
            strict=True)):
        # The layer's own input is what later steps attend to.
        new_kv.append(t_attn.project_src(x))
        hist = step.kv_hist[l_idx]
        src = SrcKV(hist.k.reshape(num * span, *hist.k.shape[2:]),
                    hist.v.reshape(num * span, *hist.v.shape[2:]))
        x = attend(t_attn, src, x, edge_index_t, r_t)
        x = pl2a_attn(ctx.pl2a_kv[l_idx], x, edge_index_pl2a, r_pl2a)
        x = a2a_attn(x, None, edge_index_a2a, r_a2a)
    return x, new_kv

"""Query-centric decoder: recurrent proposal, then GRU-based refinement (spec section 5).

The decoder reads only the tensors of ``DecoderInputs``: the target agents' recent history
(embeddings and geometry), the neighbour agents and polygons it attends to. ``build_graph``
turns those into edges and relative embeddings, and ``decode`` runs the attention stack, so
a later stage can cache ``DecoderInputs`` and run a decoder without the encoder.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.qcnet.config import QCNetConfig
from model.qcnet.graph import MAX_NEIGHBORS, radius_search
from model.qcnet.layers import AttentionLayer, FourierEmbedding, MLPLayer
from model.qcnet.modules.map_encoder import relative_pose


@dataclass
class DecoderInputs:
    """Everything the decoder reads. A targets, N neighbour agents, P polygons.

    The targets' frame is their last history step (``pos_hist[:, -1]``, ``head_hist[:, -1]``).
    """

    x_hist: Tensor  # [A, Tm, H] encoder output at the last Tm history steps
    pos_hist: Tensor  # [A, Tm, 2] city positions at those steps
    head_hist: Tensor  # [A, Tm] headings
    mask_hist: Tensor  # [A, Tm] valid steps
    mask_dst: Tensor  # [A] target has something to predict
    batch_target: Tensor  # [A] scene index
    x_nbr: Tensor  # [N, H] encoder output at step T-1
    pos_nbr: Tensor  # [N, 2]
    head_nbr: Tensor  # [N]
    valid_nbr: Tensor  # [N] valid at step T-1
    batch_nbr: Tensor  # [N]
    target_nbr: Tensor  # [A] each target's own row among the neighbours, -1 if absent
    x_pl: Tensor  # [P, H]
    pos_pl: Tensor  # [P, 2]
    orient_pl: Tensor  # [P]
    batch_pl: Tensor  # [P]
    num_scenes: int

    def to(self, device: torch.device | str) -> DecoderInputs:
        """The same inputs on ``device``."""
        return DecoderInputs(**{f.name: getattr(self, f.name).to(device, non_blocking=True)
                                if isinstance(getattr(self, f.name), Tensor)
                                else getattr(self, f.name) for f in fields(self)})

    @classmethod
    def from_scene(
        cls, batch: dict, scene: dict[str, Tensor], config: QCNetConfig
    ) -> DecoderInputs:
        """Decoder inputs for every agent of a batch, given its scene encoding."""
        steps, t2m = config.num_historical_steps, config.t2m_steps
        hist = slice(steps - t2m, steps)
        pos = batch["agent__position"][:, :steps, :2]
        head = batch["agent__heading"][:, :steps]
        valid = batch["agent__valid_mask"][:, :steps]
        x_a = scene["x_a"]
        agents = torch.arange(x_a.shape[0], device=x_a.device)
        return cls(
            x_hist=x_a[:, hist],
            pos_hist=pos[:, hist],
            head_hist=head[:, hist],
            mask_hist=valid[:, hist],
            mask_dst=batch["agent__predict_mask"].any(dim=-1),
            batch_target=batch["agent__batch"],
            x_nbr=x_a[:, -1],
            pos_nbr=pos[:, -1],
            head_nbr=head[:, -1],
            valid_nbr=valid[:, -1],
            batch_nbr=batch["agent__batch"],
            target_nbr=agents,
            x_pl=scene["x_pl"],
            pos_pl=batch["map_polygon__position"][:, :2],
            orient_pl=batch["map_polygon__orientation"],
            batch_pl=batch["map_polygon__batch"],
            num_scenes=batch["num_scenes"],
        )


    def select(self, rows: Tensor) -> DecoderInputs:
        """The same inputs for the targets ``rows`` [A'] only; neighbours and polygons stay.

        A target keeps its own row among the neighbours, so it still never attends to itself.
        """
        return replace(
            self,
            x_hist=self.x_hist[rows],
            pos_hist=self.pos_hist[rows],
            head_hist=self.head_hist[rows],
            mask_hist=self.mask_hist[rows],
            mask_dst=self.mask_dst[rows],
            batch_target=self.batch_target[rows],
            target_nbr=self.target_nbr[rows],
        )


@dataclass
class DecoderGraph:
    """Edges into the targets (destination = target index) and their relative embeddings.

    Every edge is shared by the target's K mode queries.
    """

    edge_index_t2m: Tensor  # [2, E]: source a * Tm + s indexes x_hist flattened
    r_t2m: Tensor  # [E, H]
    edge_index_pl2m: Tensor  # [2, E]: source polygon
    r_pl2m: Tensor
    edge_index_a2m: Tensor  # [2, E]: source neighbour
    r_a2m: Tensor
    edge_index_m2m: Tensor  # [2, E] over mode queries a * K + k, self-loops included

    def remap_targets(self, new_index: Tensor, t2m_steps: int, num_modes: int) -> DecoderGraph:
        """Renumber the targets: target ``a`` becomes ``new_index[a]`` ([A] long).

        Only targets with incoming edges need a meaningful entry.
        """
        def t2m_source(src: Tensor) -> Tensor:
            return new_index[src // t2m_steps] * t2m_steps + src % t2m_steps

        def mode_node(node: Tensor) -> Tensor:
            return new_index[node // num_modes] * num_modes + node % num_modes

        t2m, pl2m, a2m, m2m = (
            self.edge_index_t2m, self.edge_index_pl2m, self.edge_index_a2m, self.edge_index_m2m
        )
        return replace(
            self,
            edge_index_t2m=torch.stack([t2m_source(t2m[0]), new_index[t2m[1]]]),
            edge_index_pl2m=torch.stack([pl2m[0], new_index[pl2m[1]]]),
            edge_index_a2m=torch.stack([a2m[0], new_index[a2m[1]]]),
            edge_index_m2m=torch.stack([mode_node(m2m[0]), mode_node(m2m[1])]),
        )


class QCNetDecoder(nn.Module):
    """Scene encoding -> K Laplace trajectories per agent and their mode logits."""

    def __init__(self, config: QCNetConfig) -> None:
        super().__init__()
        h, b = config.hidden_dim, config.num_freq_bands
        self.config = config
        f, r = config.num_future_steps, config.num_recurrent_steps
        self.traj_emb_h0 = nn.Parameter(torch.zeros(1, h))
        self.mode_emb = nn.Embedding(config.num_modes, h)
        self.r_t2m_emb = FourierEmbedding(4, h, b)
        self.r_pl2m_emb = FourierEmbedding(3, h, b)
        self.r_a2m_emb = FourierEmbedding(3, h, b)
        self.y_emb = FourierEmbedding(config.output_dim, h, b)
        self.traj_emb = nn.GRU(h, h, num_layers=1, bias=True, batch_first=False)

        def layer(bipartite: bool, has_pos_emb: bool) -> AttentionLayer:
            return AttentionLayer(
                h, config.num_heads, config.head_dim, config.dropout, bipartite, has_pos_emb
            )

        def layers() -> nn.ModuleList:
            return nn.ModuleList(layer(True, True) for _ in range(config.num_dec_layers))

        self.t2m_propose_attn_layers = layers()
        self.pl2m_propose_attn_layers = layers()
        self.a2m_propose_attn_layers = layers()
        self.m2m_propose_attn_layer = layer(False, False)
        self.t2m_refine_attn_layers = layers()
        self.pl2m_refine_attn_layers = layers()
        self.a2m_refine_attn_layers = layers()
        self.m2m_refine_attn_layer = layer(False, False)
        out = config.output_dim
        self.to_loc_propose_pos = MLPLayer(h, h, f * out // r)
        self.to_scale_propose_pos = MLPLayer(h, h, f * out // r)
        self.to_loc_refine_pos = MLPLayer(h, h, f * out)
        self.to_scale_refine_pos = MLPLayer(h, h, f * out)
        self.to_pi = MLPLayer(h, h, 1)

    def forward(self, batch: dict, scene: dict[str, Tensor]) -> dict[str, Tensor]:
        """Batch and scene encoding -> outputs (see ``decode``)."""
        inputs = DecoderInputs.from_scene(batch, scene, self.config)
        graph = self.build_graph(inputs)
        idle = (~inputs.mask_dst).nonzero().view(-1)
        if idle.numel() < 2:
            return self.decode(inputs, graph)
        # Targets with nothing to predict receive no messages, so each computes the same
        # function of the mode embeddings: decode one of them and share its outputs.
        keep = inputs.mask_dst.clone()
        keep[idle[0]] = True
        new_index = torch.cumsum(keep, dim=0) - 1
        new_index = torch.where(keep, new_index, new_index[idle[0]])
        out = self.decode(
            inputs.select(keep.nonzero().view(-1)),
            graph.remap_targets(new_index, inputs.mask_hist.shape[1], self.config.num_modes),
        )
        return {key: value.index_select(0, new_index) for key, value in out.items()}

    def build_graph(self, inputs: DecoderInputs) -> DecoderGraph:
        """Edges and embedded relative features, computed once for all layers and stages."""
        cfg = self.config
        t2m = inputs.mask_hist.shape[1]
        pos_m = inputs.pos_hist[:, -1]
        head_m = inputs.head_hist[:, -1]
        mask_dst = inputs.mask_dst

        ok = inputs.mask_hist & mask_dst.unsqueeze(1)
        a, s = ok.nonzero(as_tuple=True)
        edge_index_t2m = torch.stack([a * t2m + s, a])
        pose = relative_pose(inputs.pos_hist[a, s], inputs.head_hist[a, s], pos_m[a], head_m[a])
        rel_time = (s - (t2m - 1)).to(pose.dtype).unsqueeze(-1)
        r_t2m = self.r_t2m_emb(torch.cat([pose, rel_time], dim=-1), repeated_dims=(2, 3))

        # The cap is per polygon (the polygons are the queries), applied before the mask.
        a, p = radius_search(
            inputs.pos_pl, inputs.batch_pl, pos_m, inputs.batch_target,
            inputs.num_scenes, cfg.pl2m_radius, MAX_NEIGHBORS,
        )
        keep = mask_dst[a]
        a, p = a[keep], p[keep]
        edge_index_pl2m = torch.stack([p, a])
        r_pl2m = self.r_pl2m_emb(
            relative_pose(inputs.pos_pl[p], inputs.orient_pl[p], pos_m[a], head_m[a])
        )

        b, a = radius_search(
            pos_m, inputs.batch_target, inputs.pos_nbr, inputs.batch_nbr,
            inputs.num_scenes, cfg.a2m_radius, MAX_NEIGHBORS, exclude=inputs.target_nbr,
        )
        keep = inputs.valid_nbr[b] & mask_dst[a]
        b, a = b[keep], a[keep]
        edge_index_a2m = torch.stack([b, a])
        r_a2m = self.r_a2m_emb(
            relative_pose(inputs.pos_nbr[b], inputs.head_nbr[b], pos_m[a], head_m[a]),
            repeated_dims=(0,),
        )

        k = cfg.num_modes
        agents = mask_dst.nonzero().view(-1, 1, 1) * k
        modes = torch.arange(k, device=mask_dst.device)
        src = (agents + modes.view(1, -1, 1)).expand(-1, k, k).reshape(-1)
        dst = (agents + modes.view(1, 1, -1)).expand(-1, k, k).reshape(-1)
        edge_index_m2m = torch.stack([src, dst])
        return DecoderGraph(
            edge_index_t2m, r_t2m, edge_index_pl2m, r_pl2m, edge_index_a2m, r_a2m, edge_index_m2m
        )

    def decode(self, inputs: DecoderInputs, graph: DecoderGraph) -> dict[str, Tensor]:
        """Run proposal and refinement.

        Returns (agent frame at step T-1, F future steps, K modes):
            mode_queries [A, K, H] (refined, the input of ``to_pi``),
            loc_propose, scale_propose, loc_refine, scale_refine [A, K, F, 2], pi [A, K].
        """
        proposal = self.propose(inputs, graph)
        m = self.embed_proposal(proposal["loc_propose"])
        return {**proposal, **self.refine(inputs, graph, m, proposal["loc_propose"])}

    def propose(self, inputs: DecoderInputs, graph: DecoderGraph, start: Tensor | None = None
                ) -> dict[str, Tensor]:
        """Recurrent proposal from the mode embeddings (or ``start`` [A, K, H], initial mode
        queries of each target) -> loc_propose, scale_propose [A, K, F, 2].

        Steps ``rho`` of R each emit F/R steps; locations and scales are cumulative sums.
        """
        cfg = self.config
        num_targets = inputs.mask_hist.shape[0]
        k, f, h = cfg.num_modes, cfg.num_future_steps, cfg.hidden_dim
        x_t = inputs.x_hist.reshape(-1, h)
        # Sources, edges and relative embeddings do not change across the recurrent steps
        # (same layers): project their keys and values once per layer.
        prop = [
            (
                (lt.project_src(x_t), lt.project_r(graph.r_t2m)),
                (lp.project_src(inputs.x_pl), lp.project_r(graph.r_pl2m)),
                (la.project_src(inputs.x_nbr), la.project_r(graph.r_a2m)),
            )
            for lt, lp, la in zip(
                self.t2m_propose_attn_layers,
                self.pl2m_propose_attn_layers,
                self.a2m_propose_attn_layers,
                strict=True,
            )
        ]
        m = (self.mode_emb.weight.unsqueeze(0).expand(num_targets, -1, -1)  # [A, K, H]
             if start is None else start)
        locs, scales = [], []
        for _ in range(cfg.num_recurrent_steps):
            for l_idx, ((st, rt), (sp, rp), (sa, ra)) in enumerate(prop):
                m = self.t2m_propose_attn_layers[l_idx](st, m, graph.edge_index_t2m, rt)
                m = self.pl2m_propose_attn_layers[l_idx](sp, m, graph.edge_index_pl2m, rp)
                m = self.a2m_propose_attn_layers[l_idx](sa, m, graph.edge_index_a2m, ra)
            m = self.m2m_propose_attn_layer(m.reshape(-1, h), None, graph.edge_index_m2m)
            m = m.view(num_targets, k, h)
            locs.append(self.to_loc_propose_pos(m))
            scales.append(self.to_scale_propose_pos(m))
        loc_propose = torch.cumsum(torch.cat(locs, dim=-1).view(num_targets, k, f, 2), dim=-2)
        scale_propose = (
            torch.cumsum(F.elu(torch.cat(scales, dim=-1).view(num_targets, k, f, 2)) + 1.0, dim=-2)
            + 0.1
        )
        return {"loc_propose": loc_propose, "scale_propose": scale_propose}

    def embed_proposal(self, loc_propose: Tensor) -> Tensor:
        """GRU over the detached proposal [A, K, F, 2] -> refinement queries [A, K, H]."""
        num_targets, k, f, _ = loc_propose.shape
        h = self.config.hidden_dim
        y = self.y_emb(loc_propose.detach().reshape(-1, 2)).view(num_targets * k, f, h)
        h0 = self.traj_emb_h0.unsqueeze(1).expand(1, num_targets * k, h).contiguous()
        return self.traj_emb(y.transpose(0, 1), h0)[1].view(num_targets, k, h)

    def refine(
        self, inputs: DecoderInputs, graph: DecoderGraph, m: Tensor, loc_propose: Tensor
    ) -> dict[str, Tensor]:
        """Refinement from queries m [A, K, H], anchored on the detached proposal.

        Returns mode_queries [A, K, H], loc_refine, scale_refine [A, K, F, 2] and pi [A, K].
        """
        num_targets, k, f, _ = loc_propose.shape
        h = self.config.hidden_dim
        x_t = inputs.x_hist.reshape(-1, h)
        for lt, lp, la in zip(
            self.t2m_refine_attn_layers,
            self.pl2m_refine_attn_layers,
            self.a2m_refine_attn_layers,
            strict=True,
        ):
            m = lt(x_t, m, graph.edge_index_t2m, graph.r_t2m)
            m = lp(inputs.x_pl, m, graph.edge_index_pl2m, graph.r_pl2m)
            m = la(inputs.x_nbr, m, graph.edge_index_a2m, graph.r_a2m)
        m = self.m2m_refine_attn_layer(m.reshape(-1, h), None, graph.edge_index_m2m)
        m = m.view(num_targets, k, h)
        loc_refine = self.to_loc_refine_pos(m).view(num_targets, k, f, 2) + loc_propose.detach()
        scale_refine = F.elu(self.to_scale_refine_pos(m).view(num_targets, k, f, 2)) + 1.0 + 0.1
        return {
            "mode_queries": m,
            "loc_refine": loc_refine,
            "scale_refine": scale_refine,
            "pi": self.to_pi(m).squeeze(-1),
        }

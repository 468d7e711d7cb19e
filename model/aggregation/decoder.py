"""The learning-based aggregation decoder (the paper's eq. 4-6).

A QCNet decoder whose refinement query is enriched with the mode queries the frozen base
produced at the M most recent frames. The stages, split so that the aggregation sits between
them:

1. ``propose``: the base's proposal stage over the latest frame's scene context;
2. ``embed_proposal``: the GRU embedding of the (detached) proposal, i.e. the refinement
   stage's input query, which we read as the paper's "latest frame's mode query";
3. ``aggregate``: that query combined with the M cached refined queries of the same mode
   index (``add``: eq. 4, the sum over valid frames; ``mean``: their average; ``cross_attn``:
   attention from the K queries to the M x K cached ones);
4. ``refine``: the base's anchor-based refinement of the aggregated query against the same
   scene context, and the heads.

Parameter names are the base decoder's, so ``load_state_dict(base.decoder.state_dict(),
strict=False)`` initialises every shared weight; only ``cross_attn`` adds a module.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from model.config import QCNetConfig
from model.layers import AttentionLayer
from model.modules.decoder import DecoderGraph, DecoderInputs, QCNetDecoder
from pipeline.cache.batch import CacheBatch

AGGREGATIONS: tuple[str, ...] = ("add", "cross_attn", "mean")


class AggregationDecoder(QCNetDecoder):
    """Cached mode queries of M frames + the latest frame's scene -> K trajectories.

    Args:
        config: the base's configuration (the decoder predicts its F steps).
        agg: one of ``AGGREGATIONS``.
        horizon: the evaluated part of the F predicted steps (``variant.horizon_slice`` of
            the latest step); outputs and the loss cover only these H steps.
    """

    def __init__(self, config: QCNetConfig, agg: str, horizon: slice) -> None:
        super().__init__(config)
        if agg not in AGGREGATIONS:
            raise ValueError(f"unknown aggregation {agg!r}; choose one of {AGGREGATIONS}")
        self.agg = agg
        self.horizon = horizon
        if agg == "cross_attn":
            self.agg_attn_layer = AttentionLayer(
                config.hidden_dim, config.num_heads, config.head_dim, config.dropout,
                bipartite=True, has_pos_emb=False,
            )
            # Zero post-norms make both residual branches vanish: the layer starts as the
            # identity, so the decoder starts as the base decoder and learns what to take
            # from the cached queries (the gains get gradients from the first step).
            for norm in (self.agg_attn_layer.attn_postnorm, self.agg_attn_layer.ff_postnorm):
                torch.nn.init.zeros_(norm.weight)
                torch.nn.init.zeros_(norm.bias)

    def forward(self, batch: CacheBatch) -> dict[str, Tensor]:
        """A cache batch -> outputs over the horizon (see ``aggregate_decode``)."""
        return self.aggregate_decode(batch.inputs, batch.mode_queries, batch.frame_mask)

    def aggregate_decode(
        self, inputs: DecoderInputs, queries: Tensor, frame_mask: Tensor
    ) -> dict[str, Tensor]:
        """Propose, aggregate the cached queries, refine.

        Args:
            inputs: the latest frame's decoder inputs, B targets.
            queries: [B, M, K, D] cached refined mode queries, oldest frame first.
            frame_mask: [B, M] bool, frames whose queries exist.

        Returns (each target's frame at the latest step, H = horizon steps):
            mode_queries [B, K, D], loc_propose, scale_propose, loc_refine, scale_refine
            [B, K, H, 2], pi [B, K].
        """
        graph = self.build_graph(inputs)
        proposal = self.propose(inputs, graph)
        m = self.embed_proposal(proposal["loc_propose"])
        m = self.aggregate(m, queries, frame_mask)
        out = {**proposal, **self.refine(inputs, graph, m, proposal["loc_propose"])}
        for key in ("loc_propose", "scale_propose", "loc_refine", "scale_refine"):
            out[key] = out[key][:, :, self.horizon]
        return out

    def propose(self, inputs: DecoderInputs, graph: DecoderGraph) -> dict[str, Tensor]:
        """The base's proposal stage -> loc_propose, scale_propose [A, K, F, 2]."""
        cfg = self.config
        num_targets = inputs.mask_hist.shape[0]
        k, f, h = cfg.num_modes, cfg.num_future_steps, cfg.hidden_dim
        x_t = inputs.x_hist.reshape(-1, h)
        prop = [
            (lt.project_r(graph.r_t2m), lp.project_r(graph.r_pl2m), la.project_r(graph.r_a2m))
            for lt, lp, la in zip(
                self.t2m_propose_attn_layers,
                self.pl2m_propose_attn_layers,
                self.a2m_propose_attn_layers,
                strict=True,
            )
        ]
        m = self.mode_emb.weight.unsqueeze(0).expand(num_targets, -1, -1)  # [A, K, H]
        locs, scales = [], []
        for _ in range(cfg.num_recurrent_steps):
            for l_idx, (rt, rp, ra) in enumerate(prop):
                m = self.t2m_propose_attn_layers[l_idx](x_t, m, graph.edge_index_t2m, rt)
                m = self.pl2m_propose_attn_layers[l_idx](inputs.x_pl, m, graph.edge_index_pl2m, rp)
                m = self.a2m_propose_attn_layers[l_idx](inputs.x_nbr, m, graph.edge_index_a2m, ra)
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
        """GRU embedding of the detached proposal [A, K, F, 2] -> refinement queries [A, K, D]."""
        num_targets, k, f, _ = loc_propose.shape
        h = self.config.hidden_dim
        y = self.y_emb(loc_propose.detach().reshape(-1, 2)).view(num_targets * k, f, h)
        h0 = self.traj_emb_h0.unsqueeze(1).expand(1, num_targets * k, h).contiguous()
        return self.traj_emb(y.transpose(0, 1), h0)[1].view(num_targets, k, h)

    def aggregate(self, m: Tensor, queries: Tensor, frame_mask: Tensor) -> Tensor:
        """Combine the refinement queries with the cached ones of the valid frames.

        m [B, K, D], queries [B, M, K, D], frame_mask [B, M] -> [B, K, D]. Masked frames
        contribute nothing whatever they hold (``where``, not a product, so NaN stays out).
        """
        valid = frame_mask[:, :, None, None]
        if self.agg == "add":
            return m + torch.where(valid, queries, 0.0).sum(dim=1)
        if self.agg == "mean":
            count = frame_mask.sum(dim=1).clamp(min=1).to(m.dtype)[:, None, None]
            return m + torch.where(valid, queries, 0.0).sum(dim=1) / count
        num_frames, k, h = queries.shape[1:]
        # Every mode query of a target attends to all K modes of its valid frames: one edge
        # per (frame, mode) into the target, shared by its K destination replicas.
        target, frame = frame_mask.nonzero(as_tuple=True)
        modes = torch.arange(k, device=m.device)
        src = ((target * num_frames + frame)[:, None] * k + modes).reshape(-1)
        dst = target[:, None].expand(-1, k).reshape(-1)
        return self.agg_attn_layer(queries.reshape(-1, h), m, torch.stack([src, dst]))

    def refine(
        self, inputs: DecoderInputs, graph: DecoderGraph, m: Tensor, loc_propose: Tensor
    ) -> dict[str, Tensor]:
        """The base's refinement stage from queries m [A, K, D].

        Returns mode_queries [A, K, D], loc_refine, scale_refine [A, K, F, 2] (anchored on the
        detached proposal [A, K, F, 2]) and pi [A, K].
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

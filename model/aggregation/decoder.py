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
from torch import Tensor

from model.aggregation.batch import CacheBatch
from model.aggregation.losses import aggregation_loss
from model.config import QCNetConfig
from model.layers import AttentionLayer
from model.modules.decoder import DecoderInputs, QCNetDecoder

AGGREGATIONS: tuple[str, ...] = ("add", "cross_attn", "mean")


class AggregationDecoder(QCNetDecoder):
    """Cached mode queries of M frames + the latest frame's scene -> K trajectories.

    Args:
        config: the base's configuration (the decoder predicts its F steps).
        agg: one of ``AGGREGATIONS``.
        zero_init: ``cross_attn`` only: start the aggregation layer as the identity (zero
            post-norm gains) rather than with its standard initialisation.
        horizon: the evaluated part of the F predicted steps (``variant.horizon_slice`` of
            the latest step); outputs and the loss cover only these H steps.
    """

    def __init__(self, config: QCNetConfig, agg: str, horizon: slice,
                 zero_init: bool = True) -> None:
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
            # from the cached queries. With the paper's learning rate the gains barely grow
            # (docs/repro.md), so training uses the layer's standard init (zero_init=False).
            if zero_init:
                for norm in (self.agg_attn_layer.attn_postnorm,
                             self.agg_attn_layer.ff_postnorm):
                    torch.nn.init.zeros_(norm.weight)
                    torch.nn.init.zeros_(norm.bias)

    @property
    def base_hparams(self) -> dict:
        """The base's ``hyper_parameters`` (a cache's ``base_hparams``)."""
        return self.config.to_hparams()

    def loss(self, out: dict[str, Tensor], gt: Tensor, gt_mask: Tensor) -> dict[str, Tensor]:
        """The base's loss on the horizon (``aggregation_loss``)."""
        return aggregation_loss(out, gt, gt_mask)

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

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
strict=False)`` initialises every shared weight; only ``cross_attn`` and the ``propose``
injection add modules (``agg_*``).

Where the frames enter (``inject``): ``refine`` is the paper's eq. 5-6, the cached queries
reach the trajectories only through the refinement's offset on the detached proposal and
``pi``. ``propose`` also adds a learned map of their sum to the proposal's initial mode
queries, so earlier frames can move the proposed trajectories (``docs/propose.md``); the map
starts at zero, so the decoder starts as the base's.
"""

from __future__ import annotations

import torch
from torch import Tensor

from model.aggregation.batch import CacheBatch
from model.aggregation.losses import aggregation_loss
from model.qcnet.config import QCNetConfig
from model.qcnet.layers import AttentionLayer
from model.qcnet.modules.decoder import DecoderInputs, QCNetDecoder

AGGREGATIONS: tuple[str, ...] = ("add", "cross_attn", "mean")
#: Where the aggregated cached queries enter the decoder.
INJECTIONS: tuple[str, ...] = ("refine", "propose")


def frame_sum(queries: Tensor, frame_mask: Tensor) -> Tensor:
    """queries [B, M, K, D] summed over the valid frames of frame_mask [B, M] -> [B, K, D]
    (eq. 5); ``where``, not a product, so a masked frame's NaN stays out."""
    return torch.where(frame_mask[:, :, None, None], queries, 0.0).sum(dim=1)


class AggregationDecoder(QCNetDecoder):
    """Cached mode queries of M frames + the latest frame's scene -> K trajectories.

    Args:
        config: the base's configuration (the decoder predicts its F steps).
        agg: one of ``AGGREGATIONS``.
        zero_init: ``cross_attn`` only: start the aggregation layer as the identity (zero
            post-norm gains) rather than with its standard initialisation.
        horizon: the evaluated part of the F predicted steps (``variant.horizon_slice`` of
            the latest step); outputs and the loss cover only these H steps.
        inject: one of ``INJECTIONS``.
        frame_dropout: in training only, each earlier frame of each target is masked with
            this probability (the latest frame never is); inference uses every valid frame.
    """

    def __init__(self, config: QCNetConfig, agg: str, horizon: slice,
                 zero_init: bool = True, inject: str = "refine",
                 frame_dropout: float = 0.0) -> None:
        super().__init__(config)
        if agg not in AGGREGATIONS:
            raise ValueError(f"unknown aggregation {agg!r}; choose one of {AGGREGATIONS}")
        if inject not in INJECTIONS:
            raise ValueError(f"unknown injection {inject!r}; choose one of {INJECTIONS}")
        if not 0.0 <= frame_dropout < 1.0:
            raise ValueError(f"frame_dropout must be in [0, 1), got {frame_dropout}")
        self.agg = agg
        self.horizon = horizon
        self.inject = inject
        self.frame_dropout = frame_dropout
        if inject == "propose":
            self.agg_propose_proj = torch.nn.Linear(config.hidden_dim, config.hidden_dim)
            torch.nn.init.zeros_(self.agg_propose_proj.weight)
            torch.nn.init.zeros_(self.agg_propose_proj.bias)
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
        if self.training and self.frame_dropout > 0:
            frame_mask = self.drop_frames(frame_mask)
        graph = self.build_graph(inputs)
        start = None
        if self.inject == "propose":
            start = self.mode_emb.weight + self.agg_propose_proj(frame_sum(queries, frame_mask))
        proposal = self.propose(inputs, graph, start)
        m = self.embed_proposal(proposal["loc_propose"])
        m = self.aggregate(m, queries, frame_mask)
        out = {**proposal, **self.refine(inputs, graph, m, proposal["loc_propose"])}
        for key in ("loc_propose", "scale_propose", "loc_refine", "scale_refine"):
            out[key] = out[key][:, :, self.horizon]
        return out

    def drop_frames(self, frame_mask: Tensor) -> Tensor:
        """frame_mask [B, M] with each earlier frame masked with probability
        ``frame_dropout`` (torch's generator, so a seeded run draws the same masks)."""
        keep = torch.rand(frame_mask.shape, device=frame_mask.device) >= self.frame_dropout
        keep[:, -1] = True
        return frame_mask & keep

    def aggregate(self, m: Tensor, queries: Tensor, frame_mask: Tensor) -> Tensor:
        """Combine the refinement queries with the cached ones of the valid frames.

        m [B, K, D], queries [B, M, K, D], frame_mask [B, M] -> [B, K, D]. Masked frames
        contribute nothing whatever they hold (``frame_sum``).
        """
        if self.agg == "add":
            return m + frame_sum(queries, frame_mask)
        if self.agg == "mean":
            count = frame_mask.sum(dim=1).clamp(min=1).to(m.dtype)[:, None, None]
            return m + frame_sum(queries, frame_mask) / count
        num_frames, k, h = queries.shape[1:]
        # Every mode query of a target attends to all K modes of its valid frames: one edge
        # per (frame, mode) into the target, shared by its K destination replicas.
        target, frame = frame_mask.nonzero(as_tuple=True)
        modes = torch.arange(k, device=m.device)
        src = ((target * num_frames + frame)[:, None] * k + modes).reshape(-1)
        dst = target[:, None].expand(-1, k).reshape(-1)
        return self.agg_attn_layer(queries.reshape(-1, h), m, torch.stack([src, dst]))

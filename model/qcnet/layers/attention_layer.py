"""Graph attention with relative embeddings, gating and sandwich norms (spec section 2.4)."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from model.qcnet.graph import segment_softmax

# Edges per block in the attention loops (divided by the number of destination replicas).
_BLOCK_EDGES = 4096


class RelKV(NamedTuple):
    """Projected relative embeddings of a set of edges: ``to_k_r`` and ``to_v_r`` of LN(r)."""

    k: Tensor  # [E, heads, head_dim]
    v: Tensor  # [E, heads, head_dim]


class SrcKV(NamedTuple):
    """Keys and values of a bipartite layer's sources: ``to_k``, ``to_v`` of LN(x_src)."""

    k: Tensor  # [S, heads, head_dim]
    v: Tensor  # [S, heads, head_dim]


class AttentionLayer(nn.Module):
    """One attention block: ``x_dst + LN(attn)``, then ``+ LN(ff)``.

    Destinations may carry a replica axis ``[N, K, H]`` whose K rows share the edges of
    their node (the decoder's modes): keys and values are computed once per edge and only
    the queries differ, which matches the reference's K-fold replicated edge sets.
    """

    def __init__(
        self,
        hidden_dim: int,
        num_heads: int,
        head_dim: int,
        dropout: float,
        bipartite: bool,
        has_pos_emb: bool,
    ) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = head_dim
        self.has_pos_emb = has_pos_emb
        self.bipartite = bipartite
        self.scale = head_dim**-0.5
        attn_dim = num_heads * head_dim
        self.to_q = nn.Linear(hidden_dim, attn_dim)
        self.to_k = nn.Linear(hidden_dim, attn_dim, bias=False)
        self.to_v = nn.Linear(hidden_dim, attn_dim)
        if has_pos_emb:
            self.to_k_r = nn.Linear(hidden_dim, attn_dim, bias=False)
            self.to_v_r = nn.Linear(hidden_dim, attn_dim)
        self.to_s = nn.Linear(hidden_dim, attn_dim)
        self.to_g = nn.Linear(attn_dim + hidden_dim, attn_dim)
        self.to_out = nn.Linear(attn_dim, hidden_dim)
        self.attn_drop = nn.Dropout(dropout)
        self.ff_mlp = nn.Sequential(
            nn.Linear(hidden_dim, hidden_dim * 4),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(hidden_dim * 4, hidden_dim),
        )
        self.attn_prenorm_x_src = nn.LayerNorm(hidden_dim)
        # A non-bipartite layer normalises its one node set once: the destination pre-norm
        # is the same module, so the state_dict lists both names with equal values.
        self.attn_prenorm_x_dst = (
            nn.LayerNorm(hidden_dim) if bipartite else self.attn_prenorm_x_src
        )
        if has_pos_emb:
            self.attn_prenorm_r = nn.LayerNorm(hidden_dim)
        self.attn_postnorm = nn.LayerNorm(hidden_dim)
        self.ff_prenorm = nn.LayerNorm(hidden_dim)
        self.ff_postnorm = nn.LayerNorm(hidden_dim)

    def project_r(self, r: Tensor) -> RelKV:
        """Relative embeddings [E, H] -> their key and value terms (reusable across calls)."""
        r = self.attn_prenorm_r(r)
        shape = (-1, self.num_heads, self.head_dim)
        return RelKV(self.to_k_r(r).view(shape), self.to_v_r(r).view(shape))

    def project_src(self, x_src: Tensor) -> SrcKV:
        """Source features [S, H] -> their keys and values (reusable across calls)."""
        src = self.attn_prenorm_x_src(x_src)
        shape = (-1, self.num_heads, self.head_dim)
        return SrcKV(self.to_k(src).view(shape), self.to_v(src).view(shape))

    def forward(
        self,
        x_src: Tensor | SrcKV,
        x_dst: Tensor | None,
        edge_index: Tensor,
        r: Tensor | RelKV | None = None,
    ) -> Tensor:
        """Update destinations from sources along ``edge_index`` [2, E].

        Args:
            x_src: [S, H] source features, or their ``project_src`` result (bipartite only);
                for a non-bipartite layer also the destinations.
            x_dst: [N, H] or [N, K, H] destinations (bipartite only), or None.
            edge_index: row 0 source index in [0, S), row 1 destination node in [0, N).
            r: [E, H] relative embeddings, their ``project_r`` result, or None.

        Returns:
            Updated destinations, shaped like ``x_dst`` (or ``x_src`` if non-bipartite).
        """
        if self.bipartite:
            assert x_dst is not None
            src = x_src if isinstance(x_src, SrcKV) else self.project_src(x_src)
            dst = self.attn_prenorm_x_dst(x_dst)
            base = x_dst
        else:
            assert isinstance(x_src, Tensor)
            dst = self.attn_prenorm_x_src(x_src)
            shape = (-1, self.num_heads, self.head_dim)
            src = SrcKV(self.to_k(dst).view(shape), self.to_v(dst).view(shape))
            base = x_src
        return self._residual(base, self._attn_block(src, dst, edge_index, r))

    def update(self, x: Tensor, nodes: Tensor, edge_index: Tensor,
               r: Tensor | RelKV | None = None) -> Tensor:
        """A non-bipartite layer's output at ``nodes`` only: ``x`` [N, H] every node (the
        sources), ``edge_index`` row 1 indexing into ``nodes`` -> [len(nodes), H], equal to
        ``forward(x, None, ...)[nodes]`` over the same edges."""
        assert not self.bipartite
        base = x[nodes]
        attn = self._attn_block(self.project_src(x), self.attn_prenorm_x_src(base),
                                edge_index, r)
        return self._residual(base, attn)

    def _residual(self, base: Tensor, attn: Tensor) -> Tensor:
        x = base + self.attn_postnorm(attn)
        return x + self.ff_postnorm(self.ff_mlp(self.ff_prenorm(x)))

    def _attn_block(
        self, src: SrcKV, dst: Tensor, edge_index: Tensor, r: Tensor | RelKV | None
    ) -> Tensor:
        """Source keys/values and normalised destinations [N, (K,) H] -> attention output.

        Edges are processed in blocks so that the per-edge keys, values and messages stay
        in cache: only the [E, K, heads] scores and the [E, heads, dim] values of the whole
        edge set are ever materialised.
        """
        heads, dim = self.num_heads, self.head_dim
        num_dst = dst.shape[0]
        dst3 = dst.reshape(num_dst, -1, dst.shape[-1])  # [N, K, H]
        reps = dst3.shape[1]
        q = self.to_q(dst3).view(num_dst, reps, heads, dim)
        k_src, v_src = src
        j, i = edge_index[0], edge_index[1]
        block = max(256, _BLOCK_EDGES // reps)
        # split(), not slicing: its backward assembles the block gradients in one pass,
        # where each slice's backward would write a full-size zero tensor.
        src_blocks, dst_blocks = j.split(block), i.split(block)
        if r is None or not self.has_pos_emb:
            rel_blocks: list[RelKV | None] = [None] * len(src_blocks)
        elif isinstance(r, Tensor):
            rel_blocks = [self.project_r(rb) for rb in r.split(block)]
        else:
            rel_blocks = [RelKV(kb, vb) for kb, vb in zip(
                r.k.split(block), r.v.split(block), strict=True
            )]
        sims, values = [], []
        for jb, ib, rel in zip(src_blocks, dst_blocks, rel_blocks, strict=True):
            k = k_src.index_select(0, jb)
            v = v_src.index_select(0, jb)
            if rel is not None:
                k = k + rel.k
                v = v + rel.v
            sim = (q.index_select(0, ib) * k.unsqueeze(1)).sum(dim=-1)  # [e, K, heads]
            sims.append(sim * self.scale)
            values.append(v)
        agg = q.new_zeros(num_dst, reps, heads, dim)
        if sims:
            attn = self.attn_drop(segment_softmax(torch.cat(sims), i, num_dst))
            for v, ib, ab in zip(values, dst_blocks, attn.split(block), strict=True):
                msg = v.unsqueeze(1) * ab.unsqueeze(-1)  # [e, K, heads, dim]
                agg = agg.index_add_(0, ib, msg)
        agg = agg.view(num_dst, reps, heads * dim)
        gate = torch.sigmoid(self.to_g(torch.cat([agg, dst3], dim=-1)))
        out = agg + gate * (self.to_s(dst3) - agg)
        return self.to_out(out).view(dst.shape[:-1] + (-1,))

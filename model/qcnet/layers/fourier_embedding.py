"""Fourier-feature embedding of continuous inputs (spec section 2.2)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# Rows per block of the continuous path: the [D, rows, 2B+1] features and hidden layers of a
# block stay in cache, which is over twice as fast as one pass over 1e5 edges.
_BLOCK_ROWS = 4096


class FourierEmbedding(nn.Module):
    """Embed ``D`` continuous features (plus optional categorical rows) into ``H`` channels.

    Each input dimension ``i`` gets its own frequency row ``freqs.weight[i]`` and its own
    MLP ``mlps.{i}`` over ``[cos x B, sin x B, raw]``; the per-dimension outputs and the
    categorical embeddings are summed and passed through ``to_out``.
    """

    def __init__(self, input_dim: int, hidden_dim: int, num_freq_bands: int) -> None:
        super().__init__()
        self.input_dim = input_dim
        self.hidden_dim = hidden_dim
        if input_dim > 0:
            self.freqs = nn.Embedding(input_dim, num_freq_bands)
            self.mlps = nn.ModuleList(
                nn.Sequential(
                    nn.Linear(2 * num_freq_bands + 1, hidden_dim),
                    nn.LayerNorm(hidden_dim),
                    nn.ReLU(inplace=True),
                    nn.Linear(hidden_dim, hidden_dim),
                )
                for _ in range(input_dim)
            )
        self.to_out = nn.Sequential(
            nn.LayerNorm(hidden_dim),
            nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, hidden_dim),
        )

    def forward(
        self,
        continuous: Tensor | None = None,
        categorical: Sequence[Tensor] = (),
        repeated_dims: Sequence[int] = (),
    ) -> Tensor:
        """``continuous`` [N, D] and ``categorical`` rows [N, H] each -> [N, H].

        ``repeated_dims`` names input dimensions whose values repeat a lot (integer time
        offsets, distances shared by both directions of an edge): their MLPs run once per
        distinct value. The result is the same up to float rounding; only the work shrinks.
        """
        x = None
        if categorical:
            x = categorical[0]
            for emb in categorical[1:]:
                x = x + emb
        if continuous is not None and self.input_dim > 0:
            # continuous part first, categorical sum added last, as in the reference
            z = self._continuous(continuous, repeated_dims)
            x = z if x is None else z + x
        if x is None:
            raise ValueError("FourierEmbedding needs continuous or categorical inputs")
        return self.to_out(x)

    def _continuous(self, c: Tensor, repeated_dims: Sequence[int]) -> Tensor:
        """[N, D] -> sum over dimensions of the per-dimension MLPs, [N, H], in row blocks."""
        if c.shape[0] == 0:  # e.g. no two agents within a2a_radius at any encoded step
            return c.new_zeros(0, self.hidden_dim)
        tables: dict[int, tuple[Tensor, Tensor]] = {}
        if not c.requires_grad:  # unique() would cut the gradient to the raw inputs
            for d in repeated_dims:
                values, inverse = torch.unique(c[:, d], return_inverse=True)
                table = torch.cat(
                    [self._embed(v, [d])[0] for v in values.unsqueeze(1).split(_BLOCK_ROWS)]
                )
                tables[d] = (table, inverse)
        fresh = [d for d in range(self.input_dim) if d not in tables]
        # split(), not slicing: its backward assembles the block gradients in one pass.
        fresh_blocks = c[:, fresh].split(_BLOCK_ROWS) if fresh else None
        inverse_blocks = {d: inv.split(_BLOCK_ROWS) for d, (_, inv) in tables.items()}
        blocks = []
        for n in range(-(-c.shape[0] // _BLOCK_ROWS)):
            computed = iter(self._embed(fresh_blocks[n], fresh)) if fresh_blocks else iter(())
            acc = None
            for d in range(self.input_dim):
                if d in tables:
                    z = tables[d][0].index_select(0, inverse_blocks[d][n])
                else:
                    z = next(computed)
                acc = z if acc is None else acc + z
            blocks.append(acc)
        return torch.cat(blocks) if len(blocks) > 1 else blocks[0]

    def _embed(self, c: Tensor, dims: Sequence[int]) -> list[Tensor]:
        """Values [n, len(dims)] -> the MLP output of each listed dimension, [n, H] each.

        The first layers run as one batched matmul over a [len(dims), n, 2B+1] layout; the
        rest per dimension (measured faster than batching them too).
        """
        mlps = [self.mlps[d] for d in dims]
        ct = c.t().unsqueeze(-1)  # [D, n, 1]
        freqs = self.freqs.weight[list(dims)] if len(dims) < self.input_dim else self.freqs.weight
        # ((c * f) * 2) * pi as in the reference: doubling f first is exact, so this equals it.
        theta = ct * (freqs * 2).unsqueeze(1) * math.pi  # [D, n, B]
        feats = torch.cat([theta.cos(), theta.sin(), ct], dim=-1)  # [D, n, 2B+1]
        w0 = torch.stack([m[0].weight for m in mlps]).transpose(1, 2)  # [D, 2B+1, H]
        b0 = torch.stack([m[0].bias for m in mlps]).unsqueeze(1)  # [D, 1, H]
        h = torch.baddbmm(b0, feats, w0)
        out = []
        for hd, mlp in zip(h, mlps, strict=True):
            norm, last = mlp[1], mlp[3]
            hd = F.layer_norm(hd, norm.normalized_shape, norm.weight, norm.bias, norm.eps)
            out.append(F.linear(torch.relu_(hd), last.weight, last.bias))
        return out

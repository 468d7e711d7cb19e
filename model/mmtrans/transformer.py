"""Pre-norm transformer blocks of mmTransformer, over any leading batch axes.

Tokens are ``[..., N, D]``; attention runs over the last-but-one axis. Keys may broadcast
against queries on the leading axes (``[B, 1, L, D]`` keys serve ``[B, A, K, D]`` queries),
and a key mask ``[..., N_k]`` (True = real token) broadcasts the same way.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

#: Score given to masked keys: a large finite value, so that a row with every key masked
#: averages all of them (as the public code does) instead of giving NaN.
MASKED_SCORE = -1e9


def sinusoidal_table(num_positions: int, dim: int) -> Tensor:
    """The transformer's sine/cosine position table -> [num_positions, dim] (float32)."""
    position = torch.arange(0, num_positions).unsqueeze(1).float()
    frequency = torch.exp(torch.arange(0, dim, 2).float() * -(math.log(10000.0) / dim))
    table = torch.zeros(num_positions, dim)
    table[:, 0::2] = torch.sin(position * frequency)
    table[:, 1::2] = torch.cos(position * frequency)
    return table


class MultiHeadAttention(nn.Module):
    """Scaled dot-product attention with ``num_heads`` heads and an output projection."""

    def __init__(self, dim: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.to_q = nn.Linear(dim, dim)
        self.to_k = nn.Linear(dim, dim)
        self.to_v = nn.Linear(dim, dim)
        self.to_out = nn.Linear(dim, dim)
        self.attn_drop = nn.Dropout(dropout)

    def _split(self, x: Tensor) -> Tensor:
        """[..., N, D] -> [..., heads, N, D / heads]."""
        return x.unflatten(-1, (self.num_heads, self.head_dim)).transpose(-3, -2)

    def forward(self, query: Tensor, key: Tensor, value: Tensor,
                key_mask: Tensor | None = None) -> Tensor:
        """query [..., Nq, D], key and value [..., Nk, D], key_mask [..., Nk] -> [..., Nq, D]."""
        q, k, v = self._split(self.to_q(query)), self._split(self.to_k(key)), \
            self._split(self.to_v(value))
        scores = q @ k.transpose(-2, -1) / math.sqrt(self.head_dim)
        if key_mask is not None:
            scores = scores.masked_fill(~key_mask[..., None, None, :], MASKED_SCORE)
        weights = self.attn_drop(torch.softmax(scores, dim=-1))
        return self.to_out((weights @ v).transpose(-3, -2).flatten(-2))


class FeedForward(nn.Module):
    """``Linear -> ReLU -> Linear`` on each token."""

    def __init__(self, dim: int, hidden_dim: int, dropout: float) -> None:
        super().__init__()
        self.inner = nn.Linear(dim, hidden_dim)
        self.outer = nn.Linear(hidden_dim, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        """[..., dim] -> [..., dim]."""
        return self.outer(self.drop(torch.relu(self.inner(x))))


class EncoderLayer(nn.Module):
    """``x + attn(LN x)``, then ``x + ff(LN x)`` (self-attention of one token set)."""

    def __init__(self, dim: int, ff_dim: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = MultiHeadAttention(dim, num_heads, dropout)
        self.feed_forward = FeedForward(dim, ff_dim, dropout)
        self.self_attn_norm = nn.LayerNorm(dim)
        self.feed_forward_norm = nn.LayerNorm(dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, mask: Tensor | None) -> Tensor:
        """x [..., N, D], mask [..., N] -> [..., N, D]."""
        y = self.self_attn_norm(x)
        x = x + self.drop(self.self_attn(y, y, y, mask))
        return x + self.drop(self.feed_forward(self.feed_forward_norm(x)))


class DecoderLayer(nn.Module):
    """Self-attention of the queries, attention to a memory, feed-forward; all residual.

    As in the public code, the self-attention's queries and keys are the layer input
    itself and only its values are layer-normalised; the memory enters un-normalised (it is
    an encoder's normalised output).
    """

    def __init__(self, dim: int, ff_dim: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = MultiHeadAttention(dim, num_heads, dropout)
        self.cross_attn = MultiHeadAttention(dim, num_heads, dropout)
        self.feed_forward = FeedForward(dim, ff_dim, dropout)
        self.self_attn_norm = nn.LayerNorm(dim)
        self.cross_attn_norm = nn.LayerNorm(dim)
        self.feed_forward_norm = nn.LayerNorm(dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, memory: Tensor, memory_mask: Tensor | None) -> Tensor:
        """x [..., Nq, D], memory [..., Nk, D], memory_mask [..., Nk] -> [..., Nq, D]."""
        x = x + self.drop(self.self_attn(x, x, self.self_attn_norm(x)))
        x = x + self.drop(self.cross_attn(self.cross_attn_norm(x), memory, memory, memory_mask))
        return x + self.drop(self.feed_forward(self.feed_forward_norm(x)))


class TransformerEncoder(nn.Module):
    """``num_layers`` encoder layers and a final LayerNorm."""

    def __init__(self, num_layers: int, dim: int, ff_dim: int, num_heads: int,
                 dropout: float) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            EncoderLayer(dim, ff_dim, num_heads, dropout) for _ in range(num_layers))
        self.final_norm = nn.LayerNorm(dim)

    def forward(self, x: Tensor, mask: Tensor | None) -> Tensor:
        """x [..., N, D], mask [..., N] (True = real) or None -> [..., N, D]."""
        for layer in self.layers:
            x = layer(x, mask)
        return self.final_norm(x)


class TransformerDecoder(nn.Module):
    """``num_layers`` decoder layers and a final LayerNorm."""

    def __init__(self, num_layers: int, dim: int, ff_dim: int, num_heads: int,
                 dropout: float) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            DecoderLayer(dim, ff_dim, num_heads, dropout) for _ in range(num_layers))
        self.final_norm = nn.LayerNorm(dim)

    def forward(self, x: Tensor, memory: Tensor, memory_mask: Tensor | None) -> Tensor:
        """x [..., Nq, D], memory [..., Nk, D], memory_mask [..., Nk] -> [..., Nq, D]."""
        for layer in self.layers:
            x = layer(x, memory, memory_mask)
        return self.final_norm(x)

"""Graph construction and scatter operations in plain torch.

Edges are ``[2, E]`` long tensors, row 0 the source and row 1 the destination, and every
softmax or sum over edges runs over the edges entering one destination.

Radius searches compare float32 squared distances strictly (``d^2 < r^2``), only between
nodes of the same *group* (scene, or scene and step), and keep at most ``max_neighbors``
candidates per query. When a query has more, the ones with the lowest candidate index win:
that is the GPU scan order of the reference's neighbour search, and it makes the result
independent of batching since per-scene offsets preserve index order.
"""

from __future__ import annotations

import torch
from torch import Tensor

#: The reference's hard-coded neighbour cap.
MAX_NEIGHBORS: int = 300

# Pairs examined per chunk of the dense search: bounds the temporary memory to ~50 MB.
_PAIRS_PER_CHUNK: int = 1 << 22


def segment_softmax(scores: Tensor, index: Tensor, num_segments: int) -> Tensor:
    """Softmax of ``scores`` [E, ...] over the entries that share ``index`` [E].

    ``exp(s - max) / (sum exp(s - max) + 1e-16)`` per segment, as in the reference; the
    max is detached, its gradient cancels analytically.
    """
    shape = (num_segments, *scores.shape[1:])
    idx = index.view(-1, *([1] * (scores.dim() - 1))).expand_as(scores)
    smax = scores.new_full(shape, float("-inf"))
    smax = smax.scatter_reduce(0, idx, scores.detach(), reduce="amax", include_self=True)
    ex = (scores - smax.index_select(0, index)).exp()
    denom = scores.new_zeros(shape).index_add_(0, index, ex) + 1e-16
    return ex / denom.index_select(0, index)


def _padded_groups(group: Tensor, num_groups: int) -> Tensor:
    """Node indices laid out per group, ascending within a group -> [G, max size], -1 pads."""
    n = group.numel()
    counts = torch.bincount(group, minlength=num_groups)
    width = int(counts.max()) if n else 0
    table = torch.full((num_groups, width), -1, dtype=torch.long, device=group.device)
    if n:
        order = torch.argsort(group, stable=True)
        starts = torch.cumsum(counts, 0) - counts
        sorted_group = group[order]
        slot = torch.arange(n, device=group.device) - starts[sorted_group]
        table[sorted_group, slot] = order
    return table


def radius_search(
    pos_query: Tensor,
    group_query: Tensor,
    pos_cand: Tensor,
    group_cand: Tensor,
    num_groups: int,
    radius: float,
    max_neighbors: int = MAX_NEIGHBORS,
    exclude: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Candidates within ``radius`` of each query, in the query's group.

    Args:
        pos_query: [Nq, 2] float32 positions; group_query: [Nq] group ids in [0, G).
        pos_cand: [Nc, 2]; group_cand: [Nc].
        exclude: optional [Nq] candidate index that a query must not pair with (itself,
            for a graph over one node set), -1 for none.

    Returns:
        ``(cand_index, query_index)``, both [E], sorted by group, query, then candidate; at
        most ``max_neighbors`` (lowest candidate indices) per query.
    """
    table_q = _padded_groups(group_query, num_groups)
    table_c = _padded_groups(group_cand, num_groups)
    width_q, width_c = table_q.shape[1], table_c.shape[1]
    device = pos_query.device
    empty = torch.empty(0, dtype=torch.long, device=device)
    if width_q == 0 or width_c == 0:
        return empty, empty
    r2 = float(radius) * float(radius)
    cap_needed = width_c > max_neighbors
    groups_per_chunk = max(1, _PAIRS_PER_CHUNK // (width_q * width_c))
    cand_out, query_out = [], []
    for g0 in range(0, num_groups, groups_per_chunk):
        tq = table_q[g0 : g0 + groups_per_chunk]  # [g, wq]
        tc = table_c[g0 : g0 + groups_per_chunk]  # [g, wc]
        pq = pos_query[tq.clamp(min=0)]  # [g, wq, 2]
        pc = pos_cand[tc.clamp(min=0)]  # [g, wc, 2]
        dx = pc[:, None, :, 0] - pq[:, :, None, 0]
        dy = pc[:, None, :, 1] - pq[:, :, None, 1]
        hits = (dx * dx + dy * dy) < r2  # [g, wq, wc]
        hits &= (tq >= 0).unsqueeze(2) & (tc >= 0).unsqueeze(1)
        if exclude is not None:
            ex = torch.where(tq >= 0, exclude[tq.clamp(min=0)], -1)
            hits &= tc.unsqueeze(1) != ex.unsqueeze(2)
        if cap_needed:
            hits &= hits.cumsum(dim=2, dtype=torch.int32) <= max_neighbors
        g, iq, ic = hits.nonzero(as_tuple=True)
        query_out.append(tq[g, iq])
        cand_out.append(tc[g, ic])
    return torch.cat(cand_out), torch.cat(query_out)


def radius_graph(
    pos: Tensor,
    group: Tensor,
    num_groups: int,
    radius: float,
    max_neighbors: int = MAX_NEIGHBORS,
) -> Tensor:
    """Edges ``j -> i`` between distinct nodes of one set within ``radius`` -> [2, E].

    At most ``max_neighbors`` sources per destination ``i``, self excluded before capping.
    """
    idx = torch.arange(pos.shape[0], device=pos.device)
    src, dst = radius_search(pos, group, pos, group, num_groups, radius, max_neighbors, idx)
    return torch.stack([src, dst])


def coalesce_max(edge_index: Tensor, edge_type: Tensor, num_nodes: int) -> tuple[Tensor, Tensor]:
    """Merge repeated edges of ``edge_index`` [2, E], keeping the maximum ``edge_type`` [E].

    Returns the unique edges sorted by (source, destination) and their merged types.
    """
    key = edge_index[0] * num_nodes + edge_index[1]
    unique_key, inverse = torch.unique(key, sorted=True, return_inverse=True)
    merged = torch.full_like(unique_key, -1).scatter_reduce(
        0, inverse, edge_type.long(), reduce="amax", include_self=True
    )
    return torch.stack([unique_key // num_nodes, unique_key % num_nodes]), merged

"""Agent encoder: per-step embeddings refined by temporal, map and social attention (spec 4).

Agent-steps are laid out agent-major, node ``a * T + t``, for every edge set; the reference
switches to step-major for the map and social layers, which yields the same edge sets.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from model.geometry import angle_between, norm2d, unit_vector
from model.qcnet.config import NUM_AGENT_TYPES, QCNetConfig
from model.qcnet.graph import MAX_NEIGHBORS, radius_graph, radius_search
from model.qcnet.layers import AttentionLayer, FourierEmbedding
from model.qcnet.modules.map_encoder import relative_pose


def temporal_edges(mask: Tensor, span: int) -> Tensor:
    """Edges ``(a, s) -> (a, t)`` for ``0 < t - s <= span`` between valid steps -> [2, E].

    ``mask`` is [A, T]; node ids are ``a * T + t``.
    """
    num_agents, num_steps = mask.shape
    t = torch.arange(num_steps, device=mask.device)
    lag = torch.arange(1, span + 1, device=mask.device)
    s = t.view(-1, 1) - lag.view(1, -1)  # [T, span]
    ok = (s >= 0).unsqueeze(0) & mask.unsqueeze(2)
    ok &= mask[:, s.clamp(min=0)]  # [A, T, span]
    a, t_idx, l_idx = ok.nonzero(as_tuple=True)
    dst = a * num_steps + t_idx
    return torch.stack([dst - lag[l_idx], dst])


class AgentEncoder(nn.Module):
    """Encodes every agent at every history step into ``x_a`` [A, T, H]."""

    def __init__(self, config: QCNetConfig) -> None:
        super().__init__()
        h, b = config.hidden_dim, config.num_freq_bands
        self.config = config
        self.type_a_emb = nn.Embedding(NUM_AGENT_TYPES, h)
        self.x_a_emb = FourierEmbedding(4, h, b)
        self.r_t_emb = FourierEmbedding(4, h, b)
        self.r_pl2a_emb = FourierEmbedding(3, h, b)
        self.r_a2a_emb = FourierEmbedding(3, h, b)

        def layers(bipartite: bool) -> nn.ModuleList:
            heads, dim, drop = config.num_heads, config.head_dim, config.dropout
            return nn.ModuleList(
                AttentionLayer(h, heads, dim, drop, bipartite, True)
                for _ in range(config.num_agent_layers)
            )

        self.t_attn_layers = layers(False)
        self.pl2a_attn_layers = layers(True)
        self.a2a_attn_layers = layers(False)

    def forward(self, batch: dict, x_pl: Tensor, history: int | None = None,
                first: int | None = None) -> Tensor:
        """Batch and polygon encodings [P, H] -> agent encodings ``x_a`` [A, T, H].

        Steps before ``config.first_encoded_step`` lie outside every output's receptive
        field; they are not encoded and come back as zeros. ``history`` and ``first``
        (default: T and that step) encode the batch's steps ``first .. history-1`` instead,
        as if its windows had ``history`` steps: ``model.qcnet.frames`` encodes the union of a
        scenario's frame windows and the start of a window that way.
        """
        cfg = self.config
        first = cfg.first_encoded_step if first is None else first
        history = cfg.num_historical_steps if history is None else history
        steps = history - first
        num_scenes = batch["num_scenes"]
        pos_all = batch["agent__position"][:, :history, :2]
        num_agents = pos_all.shape[0]
        # Motion vectors for every step, valid or not: a step next to a zero-padded one
        # gets a huge vector, and that is part of the reference's numbers. They are taken
        # before trimming so that the first encoded step keeps its true motion and validity.
        motion = torch.cat(
            [pos_all.new_zeros(num_agents, 1, 2), pos_all[:, 1:] - pos_all[:, :-1]], dim=1
        )[:, first:]
        mask = batch["agent__valid_mask"][:, first:history]
        pos = pos_all[:, first:]
        head = batch["agent__heading"][:, first:history]
        vel = batch["agent__velocity"][:, first:history, :2]
        head_vec = unit_vector(head)
        feats = torch.stack(
            [
                norm2d(motion),
                angle_between(head_vec, motion),
                norm2d(vel),
                angle_between(head_vec, vel),
            ],
            dim=-1,
        ).view(-1, 4)
        type_emb = self.type_a_emb(batch["agent__type"].long()).repeat_interleave(steps, dim=0)
        # Invalid and idle steps repeat the same features: embed distinct values once.
        x_a = self.x_a_emb(feats, [type_emb], repeated_dims=(0, 1, 2, 3))  # [A*T, H]

        pos_s = pos.reshape(-1, 2)
        head_s = head.reshape(-1)
        mask_s = mask.reshape(-1)

        edge_index_t = temporal_edges(mask, cfg.span)
        j, i = edge_index_t[0], edge_index_t[1]
        r_t = torch.cat(
            [
                relative_pose(pos_s[j], head_s[j], pos_s[i], head_s[i]),
                (j - i).to(pos.dtype).unsqueeze(-1),
            ],
            dim=-1,
        )
        # Time offsets take `span` values, relative headings repeat for steady agents.
        r_t = self.r_t_emb(r_t, repeated_dims=(2, 3))

        # Agent-step groups: same scene and same step.
        step = torch.arange(steps, device=pos.device)
        group_s = (batch["agent__batch"].view(-1, 1) * steps + step).view(-1)
        pos_pl = batch["map_polygon__position"][:, :2]
        orient_pl = batch["map_polygon__orientation"]
        # One query per polygon and step (node p * T + t): the cap is per polygon and step.
        group_q = (batch["map_polygon__batch"].view(-1, 1) * steps + step).view(-1)
        agent_step, query = radius_search(
            pos_pl.repeat_interleave(steps, dim=0), group_q, pos_s, group_s,
            num_scenes * steps, cfg.pl2a_radius, MAX_NEIGHBORS,
        )
        keep = mask_s[agent_step]
        edge_index_pl2a = torch.stack([query[keep] // steps, agent_step[keep]])
        j, i = edge_index_pl2a[0], edge_index_pl2a[1]
        r_pl2a = self.r_pl2a_emb(relative_pose(pos_pl[j], orient_pl[j], pos_s[i], head_s[i]))

        edge_index_a2a = radius_graph(
            pos_s, group_s, num_scenes * steps, cfg.a2a_radius, MAX_NEIGHBORS
        )
        keep = mask_s[edge_index_a2a[0]] & mask_s[edge_index_a2a[1]]
        edge_index_a2a = edge_index_a2a[:, keep]
        j, i = edge_index_a2a[0], edge_index_a2a[1]
        # Both directions of a pair share the distance.
        r_a2a = self.r_a2a_emb(
            relative_pose(pos_s[j], head_s[j], pos_s[i], head_s[i]), repeated_dims=(0, 2)
        )

        for t_attn, pl2a_attn, a2a_attn in zip(
            self.t_attn_layers, self.pl2a_attn_layers, self.a2a_attn_layers, strict=True
        ):
            x_a = t_attn(x_a, None, edge_index_t, r_t)
            x_a = pl2a_attn(x_pl, x_a, edge_index_pl2a, r_pl2a)
            x_a = a2a_attn(x_a, None, edge_index_a2a, r_a2a)
        x_a = x_a.view(num_agents, steps, -1)
        if first:
            x_a = torch.cat([x_a.new_zeros(num_agents, first, x_a.shape[-1]), x_a], dim=1)
        return x_a

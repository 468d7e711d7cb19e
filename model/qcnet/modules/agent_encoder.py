"""Agent encoder: per-step embeddings refined by temporal, map and social attention (spec 4).

Agent-steps are laid out agent-major, node ``a * T + t``, for every edge set; the reference
switches to step-major for the map and social layers, which yields the same edge sets.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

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
                first: int | None = None, every_layer: bool = False) -> Tensor | list[Tensor]:
        """Batch and polygon encodings [P, H] -> agent encodings ``x_a`` [A, T, H].

        Steps before ``config.first_encoded_step`` lie outside every output's receptive
        field; they are not encoded and come back as zeros. ``history`` and ``first``
        (default: T and that step) encode the batch's steps ``first .. history-1`` instead,
        as if its windows had ``history`` steps: ``model.qcnet.frames`` encodes the union of a
        scenario's frame windows that way. ``every_layer``: -> the embeddings and each
        layer's output, ``num_agent_layers + 1`` tensors [A, history, H].
        """
        cfg = self.config
        first = cfg.first_encoded_step if first is None else first
        history = cfg.num_historical_steps if history is None else history
        steps = AgentSteps.of(batch, history, first)
        x_a = self._embed(steps)
        edge_index_t, r_t = self._temporal(steps)
        (edge_index_pl2a, r_pl2a), (edge_index_a2a, r_a2a) = self._spatial(batch, steps)
        layers = [x_a]
        for t_attn, pl2a_attn, a2a_attn in zip(
            self.t_attn_layers, self.pl2a_attn_layers, self.a2a_attn_layers, strict=True
        ):
            x_a = t_attn(x_a, None, edge_index_t, r_t)
            x_a = pl2a_attn(x_pl, x_a, edge_index_pl2a, r_pl2a)
            x_a = a2a_attn(x_a, None, edge_index_a2a, r_a2a)
            layers.append(x_a)
        layers = [steps.padded(x) for x in layers]
        return layers if every_layer else layers[-1]

    def restart(self, batch: dict, x_pl: Tensor, x_layers: Sequence[Tensor],
                plan: Sequence[range], history: int, first: int) -> Tensor:
        """The batch's encoding where only some steps differ from known values.

        ``x_layers`` (``num_agent_layers + 1`` tensors [A, history, H]) hold the embeddings
        and each layer's output wherever they equal the batch's own; ``plan[l]`` are the
        steps where layer ``l``'s output must be computed from the batch instead (every step
        its next layer reads at ``plan[l + 1]`` and whose value differs). -> the last
        layer's [A, history, H], equal to ``forward``'s at ``plan[-1]`` and ``x_layers[-1]``
        elsewhere. Only edges into the planned steps are built and embedded.
        """
        steps = AgentSteps.of(batch, history, first)
        num_steps = history - first
        agents = steps.pos.shape[0]
        # Trimmed step indices (step - first) of each layer's planned steps.
        planned = [torch.arange(r.start - first, r.stop - first, device=steps.pos.device)
                   for r in plan]
        every = torch.arange(agents, device=steps.pos.device).view(-1, 1) * num_steps

        def nodes(at: Tensor) -> Tensor:  # the node ids a * S + s of every agent at steps ``at``
            return (every + at.view(1, -1)).view(-1).sort().values

        x_prev = steps.trimmed(x_layers[0]).clone()
        if len(planned[0]):
            at = nodes(planned[0])
            x_prev[at] = self._embed(steps, at)
        at_spatial = torch.cat(planned[1:]).unique()
        (edge_index_pl2a, r_pl2a), (edge_index_a2a, r_a2a) = self._spatial(
            batch, steps, at_spatial)
        edge_index_t = temporal_edges(steps.mask, self.config.span)
        t_step = edge_index_t[1] % num_steps
        layers = zip(self.t_attn_layers, self.pl2a_attn_layers, self.a2a_attn_layers,
                     x_layers[1:], planned[1:], strict=True)
        for t_attn, pl2a_attn, a2a_attn, x_known, at_steps in layers:
            x_next = steps.trimmed(x_known).clone()
            if len(at_steps):
                dst = nodes(at_steps)
                local = torch.full((agents * num_steps,), -1, dtype=torch.long,
                                   device=dst.device)
                local[dst] = torch.arange(dst.numel(), device=dst.device)
                into = torch.isin(t_step, at_steps)
                e_t = edge_index_t[:, into]
                r_t = self._relative_t(steps, e_t)
                x = t_attn.update(x_prev, dst, torch.stack([e_t[0], local[e_t[1]]]), r_t)
                into = local[edge_index_pl2a[1]] >= 0
                x = pl2a_attn(x_pl, x, torch.stack(
                    [edge_index_pl2a[0, into], local[edge_index_pl2a[1, into]]]), r_pl2a[into])
                into = local[edge_index_a2a[1]] >= 0
                x = a2a_attn(x, None, local[edge_index_a2a[:, into]], r_a2a[into])
                x_next[dst] = x
            x_prev = x_next
        return steps.padded(x_prev)

    def _embed(self, steps: AgentSteps, at: Tensor | None = None) -> Tensor:
        """The embeddings of the agent-steps ``at`` (node ids; None: all) -> [N, H]."""
        feats, types = steps.feats.view(-1, 4), steps.types.repeat_interleave(steps.count)
        if at is not None:
            feats, types = feats[at], types[at]
        # Invalid and idle steps repeat the same features: embed distinct values once.
        return self.x_a_emb(feats, [self.type_a_emb(types)], repeated_dims=(0, 1, 2, 3))

    def _relative_t(self, steps: AgentSteps, edge_index_t: Tensor) -> Tensor:
        """The temporal edges' relative embeddings [E, H]."""
        j, i = edge_index_t[0], edge_index_t[1]
        pos_s, head_s = steps.pos.reshape(-1, 2), steps.head.reshape(-1)
        r_t = torch.cat(
            [
                relative_pose(pos_s[j], head_s[j], pos_s[i], head_s[i]),
                (j - i).to(pos_s.dtype).unsqueeze(-1),
            ],
            dim=-1,
        )
        # Time offsets take `span` values, relative headings repeat for steady agents.
        return self.r_t_emb(r_t, repeated_dims=(2, 3))

    def _temporal(self, steps: AgentSteps) -> tuple[Tensor, Tensor]:
        """Every temporal edge [2, E] and its relative embedding [E, H]."""
        edge_index_t = temporal_edges(steps.mask, self.config.span)
        return edge_index_t, self._relative_t(steps, edge_index_t)

    def _spatial(self, batch: dict, steps: AgentSteps, at: Tensor | None = None
                 ) -> tuple[tuple[Tensor, Tensor], tuple[Tensor, Tensor]]:
        """The map-to-agent and agent-to-agent edges (node ids ``a * S + s``) and their
        relative embeddings, into the agent-steps at trimmed steps ``at`` (None: all)."""
        cfg = self.config
        count = steps.count
        step = torch.arange(count, device=steps.pos.device) if at is None else at
        width = step.numel()
        pos = steps.pos[:, step].reshape(-1, 2)
        head = steps.head[:, step].reshape(-1)
        mask = steps.mask[:, step].reshape(-1)
        # Node id of the searched agent-step k = a * width + w in the full layout.
        agents = steps.pos.shape[0]
        full = (torch.arange(agents, device=pos.device).view(-1, 1) * count
                + step.view(1, -1)).view(-1)
        num_scenes = batch["num_scenes"]
        # Agent-step groups: same scene and same step.
        local = torch.arange(width, device=pos.device)
        group_s = (batch["agent__batch"].view(-1, 1) * width + local).view(-1)
        pos_pl = batch["map_polygon__position"][:, :2]
        orient_pl = batch["map_polygon__orientation"]
        # One query per polygon and step (node p * S + s): the cap is per polygon and step.
        group_q = (batch["map_polygon__batch"].view(-1, 1) * width + local).view(-1)
        agent_step, query = radius_search(
            pos_pl.repeat_interleave(width, dim=0), group_q, pos, group_s,
            num_scenes * width, cfg.pl2a_radius, MAX_NEIGHBORS,
        )
        keep = mask[agent_step]
        j, i = query[keep] // width, agent_step[keep]
        r_pl2a = self.r_pl2a_emb(relative_pose(pos_pl[j], orient_pl[j], pos[i], head[i]))
        pl2a = (torch.stack([j, full[i]]), r_pl2a)

        edge_index_a2a = radius_graph(pos, group_s, num_scenes * width, cfg.a2a_radius,
                                      MAX_NEIGHBORS)
        keep = mask[edge_index_a2a[0]] & mask[edge_index_a2a[1]]
        j, i = edge_index_a2a[:, keep]
        # Both directions of a pair share the distance.
        r_a2a = self.r_a2a_emb(
            relative_pose(pos[j], head[j], pos[i], head[i]), repeated_dims=(0, 2)
        )
        return pl2a, (full[torch.stack([j, i])], r_a2a)


@dataclass(frozen=True)
class AgentSteps:
    """The encoded steps ``first .. history-1`` of a batch's agents: what the embeddings
    and edges are computed from."""

    first: int
    pos: Tensor  # [A, S, 2]
    head: Tensor  # [A, S]
    mask: Tensor  # [A, S] valid
    feats: Tensor  # [A, S, 4] the embedded motion and velocity features
    types: Tensor  # [A] agent type

    @property
    def count(self) -> int:
        """S, the number of encoded steps."""
        return self.pos.shape[1]

    @classmethod
    def of(cls, batch: dict, history: int, first: int) -> AgentSteps:
        pos_all = batch["agent__position"][:, :history, :2]
        num_agents = pos_all.shape[0]
        # Motion vectors for every step, valid or not: a step next to a zero-padded one
        # gets a huge vector, and that is part of the reference's numbers. They are taken
        # before trimming so that the first encoded step keeps its true motion and validity.
        motion = torch.cat(
            [pos_all.new_zeros(num_agents, 1, 2), pos_all[:, 1:] - pos_all[:, :-1]], dim=1
        )[:, first:]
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
        )
        return cls(first, pos_all[:, first:], head, batch["agent__valid_mask"][:, first:history],
                   feats, batch["agent__type"].long())

    def padded(self, x_a: Tensor) -> Tensor:
        """Node rows [A*S, H] -> [A, first + S, H], zeros before ``first``."""
        x_a = x_a.view(self.pos.shape[0], self.count, -1)
        if self.first:
            x_a = torch.cat([x_a.new_zeros(x_a.shape[0], self.first, x_a.shape[-1]), x_a], 1)
        return x_a

    def trimmed(self, x_a: Tensor) -> Tensor:
        """[A, first + S, H] -> node rows [A*S, H] (``padded``'s inverse)."""
        return x_a[:, self.first:].reshape(-1, x_a.shape[-1])

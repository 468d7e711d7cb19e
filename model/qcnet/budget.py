"""Size base forwards by the memory they need: the encoder's graph edges, planned up front.

The base's peak memory on a batch grows with the edges its encoder embeds and attends over
(each edge gets a Fourier embedding and attention terms of ``hidden_dim`` floats), not with
the number of windows: agent-agent edges grow with the square of a scene's density, so a
dense window costs many light ones. ``window_edges`` counts a window's edges from its
positions and the configuration's radii with numpy (no model), ``plan_batches`` packs
windows in order into batches of at most ``budget`` edges.

The plan is a pure function of the windows and the budget, never of memory measured at run
time, so a rerun forwards the same batches. A window larger than the budget forms a batch
of its own.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from model.qcnet.config import QCNetConfig
from model.qcnet.graph import MAX_NEIGHBORS

#: Default edges per base forward. Keeps one CPU worker with the ``full`` base under about
#: 4 GiB on the densest AV2 scenes (190 agents, 169 polygons): see docs/design.md, "Memory".
DEFAULT_BATCH_EDGES = 1_500_000


def _neighbours(d2: np.ndarray, radius: float, valid: np.ndarray) -> int:
    """Edges of one set of queries [..., Q, N] within ``radius``, capped per query."""
    hits = (d2 <= np.float32(radius) ** 2) & valid
    return int(np.minimum(hits.sum(-1), MAX_NEIGHBORS).sum())


def window_edges(window: Mapping[str, np.ndarray], config: QCNetConfig,
                 history: int | None = None, first: int | None = None) -> int:
    """The edges the base's encoder builds for one window (``cut_window`` layout), plus its
    agent-steps and polygons (nodes cost memory too); ``history`` and ``first`` as for
    ``AgentEncoder.forward``."""
    t = config.num_historical_steps if history is None else history
    first = config.first_encoded_step if first is None else first
    valid = np.asarray(window["agent__valid_mask"])[:, first:t]  # [A, S]
    pos = np.asarray(window["agent__position"], np.float32)[:, first:t, :2].transpose(1, 0, 2)
    pl = np.asarray(window["map_polygon__position"], np.float32)[:, :2]
    on = valid.T  # [S, A]
    agent_steps = int(on.sum())
    temporal = agent_steps * config.span
    d2 = ((pos[:, :, None] - pos[:, None]) ** 2).sum(-1)  # [S, A, A]
    pair = on[:, :, None] & on[:, None]
    pair &= ~np.eye(len(valid), dtype=bool)[None]
    a2a = _neighbours(d2, config.a2a_radius, pair)
    d2 = ((pl[None, :, None] - pos[:, None]) ** 2).sum(-1)  # [S, P, A]
    pl2a = _neighbours(d2, config.pl2a_radius, on[:, None, :])
    d2 = ((pl[:, None] - pl[None]) ** 2).sum(-1)
    pl2pl = _neighbours(d2, config.pl2pl_radius, ~np.eye(len(pl), dtype=bool))
    return agent_steps + len(pl) + temporal + a2a + pl2a + pl2pl


def plan_batches(costs: Sequence[int], budget: int | None,
                 max_windows: int | None = None) -> list[int]:
    """Sizes of consecutive batches over windows of ``costs``: each takes the longest run
    that fits ``budget`` (and ``max_windows``), one window at least. ``None``: no limit."""
    sizes, start = [], 0
    while start < len(costs):
        end, total = start, 0
        while end < len(costs) and (end == start or (
                (budget is None or total + costs[end] <= budget)
                and (max_windows is None or end - start < max_windows))):
            total += costs[end]
            end += 1
        sizes.append(end - start)
        start = end
    return sizes

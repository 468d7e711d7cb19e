"""Edge budgets of base forwards: the cost of a window, the plan, and the cache task's use."""

from __future__ import annotations

import numpy as np
import torch
from av2_testing import tiny_base_config

from model.qcnet.budget import plan_batches, window_edges
from model.qcnet.config import QCNetConfig
from model.qcnet.frames import encode_frames, restart_steps
from model.qcnet.network import QCNet
from model.variant import V50_60
from pipeline.cache.writer import PartBuilder
from pipeline.online.scenes import dense_windows


def test_plan_is_greedy_in_order() -> None:
    assert plan_batches([5, 5, 5], 10) == [2, 1]
    assert plan_batches([5, 5, 5], 15) == [3]
    # A window over the budget runs alone; the plan goes on after it.
    assert plan_batches([3, 20, 4, 4, 4], 10) == [1, 1, 2, 1]
    assert plan_batches([1] * 7, None, max_windows=3) == [3, 3, 1]
    assert plan_batches([1] * 7, 100, max_windows=None) == [7]
    assert plan_batches([], 10) == []


def test_edges_grow_with_density_not_only_agents() -> None:
    config = QCNetConfig.for_variant(V50_60, "full")
    sparse = window_edges(dense_windows(V50_60, 40, 50, extent=80.0)[-1], config)
    crowded = window_edges(dense_windows(V50_60, 80, 50, extent=80.0)[-1], config)
    # Twice the agents on the same area: agent-agent edges about four times as many.
    assert crowded > 2.5 * sparse
    # Nodes and temporal edges alone would be linear in the agents.
    window = dense_windows(V50_60, 80, 50)[-1]
    linear = int(window["agent__valid_mask"][:, :50].sum()) * (1 + config.span) + 50
    assert window_edges(window, config) > 2 * linear


def test_plain_part_builder_forwards_the_plan_of_all_its_windows() -> None:
    """The batches do not depend on how the scenarios arrive, only on the windows' edges."""
    torch.manual_seed(0)
    config = tiny_base_config(V50_60)
    model = QCNet(config).eval()
    scenes = [dense_windows(V50_60, agents, 30, seed=seed)
              for seed, agents in enumerate((12, 40, 20))]
    costs = [window_edges(w, config) for scene in scenes for w in scene]
    budget = 3 * int(np.median(costs))
    seen: list[int] = []
    builder = PartBuilder(model, V50_60, "scored", True, "cpu", None,
                          lambda windows: seen.append(len(windows)), batch_edges=budget,
                          build="plain")
    for i, scene in enumerate(scenes):
        builder.add_windows(f"s{i}", lambda scene=scene: scene)
    arrays = builder.finish()
    assert seen == plan_batches(costs, budget) and len(seen) > 3
    assert len(arrays["mode_queries"]) == len(builder.track_ids) > 0


def test_shared_build_restarts_window_starts_within_the_budget(monkeypatch) -> None:
    """The shared build's restarted window starts (a ``full`` configuration has them) go
    through the encoder in batches of at most the budget, each later frame once."""
    config = QCNetConfig.for_variant(V50_60, "full")
    restart = restart_steps(config)
    assert list(restart) == [20]
    windows = dense_windows(V50_60, 12, 20)
    costs = [window_edges(w, config, restart.stop, 0) for w in windows[1:]]
    budget = 2 * max(costs)
    seen: list[int] = []
    model = QCNet(config).eval()
    restart_frames = model.encoder.agent_encoder.restart

    def counted(batch, x_pl, x_layers, plan, history, first):
        assert history == restart.stop
        seen.append(int(batch["num_scenes"]))
        return restart_frames(batch, x_pl, x_layers, plan, history, first)

    monkeypatch.setattr(model.encoder.agent_encoder, "restart", counted)
    with torch.inference_mode():
        encode_frames(model, windows, batch_edges=budget)
    assert seen == plan_batches(costs, budget) and sum(seen) == len(windows) - 1
    assert max(seen) == 2

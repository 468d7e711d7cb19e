"""Helpers of the tests that use the parity fixture: its files, and synthetic scenes."""

from __future__ import annotations

import numpy as np
from shared_fixtures import PARITY_DIR

CHECKPOINT = PARITY_DIR / "qcnet_av2_random.ckpt"
SCENARIO_IDS = sorted(
    p.name.removeprefix("features_").removesuffix(".npz")
    for p in PARITY_DIR.glob("features_*.npz")
)
AUSTIN = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


def load_features(scenario_id: str) -> dict[str, np.ndarray]:
    """A fixture scene: the model inputs of ``features_<id>.npz`` without ``vocab_*``."""
    with np.load(PARITY_DIR / f"features_{scenario_id}.npz") as data:
        return {k: data[k] for k in data.files if not k.startswith("vocab_")}


def load_expected(scenario_id: str) -> dict[str, np.ndarray]:
    with np.load(PARITY_DIR / f"expected_{scenario_id}.npz") as data:
        return {k: data[k] for k in data.files}


def synthetic_scene(
    rng: np.random.Generator,
    num_agents: int,
    num_polygons: int,
    num_steps: int,
    history: int,
    extent: float = 60.0,
) -> dict[str, np.ndarray]:
    """A random scene with the fixture's keys and dtypes (agents moving, lanes of 4 points)."""
    start = rng.uniform(-extent, extent, (num_agents, 1, 2))
    heading = rng.uniform(-np.pi, np.pi, (num_agents, 1))
    speed = rng.uniform(0.0, 1.5, (num_agents, 1))
    steps = np.arange(num_steps)[None, :]
    xy = start + np.stack([np.cos(heading), np.sin(heading)], -1) * (speed * steps)[..., None]
    observed = rng.random((num_agents, num_steps)) > 0.1
    observed[:, history - 1] = rng.random(num_agents) > 0.2
    valid = observed.copy()
    valid[:, 0] = False
    valid[:, 1:history] &= observed[:, : history - 1]
    predict = np.zeros_like(observed)
    predict[:, history:] = observed[:, history:] & observed[:, history - 1 : history]
    position = np.zeros((num_agents, num_steps, 3), np.float32)
    position[..., :2] = np.where(observed[..., None], xy, 0.0)
    velocity = np.zeros_like(position)
    velocity[..., :2] = np.where(observed[..., None], speed[..., None] * 10.0, 0.0)
    heads = np.where(observed, np.repeat(heading, num_steps, 1), 0.0).astype(np.float32)

    pts_per_pl = 4
    pl_pos = rng.uniform(-extent, extent, (num_polygons, 2)).astype(np.float32)
    pl_orient = rng.uniform(-np.pi, np.pi, num_polygons).astype(np.float32)
    num_points = num_polygons * pts_per_pl
    offsets = np.arange(pts_per_pl)[None, :, None] * 2.0
    unit = np.stack([np.cos(pl_orient), np.sin(pl_orient)], -1)[:, None]
    pt_pos = (pl_pos[:, None] + offsets * unit).reshape(-1, 2)
    edges = np.array([[i, i + 1] for i in range(num_polygons - 1)], np.int64).reshape(-1, 2).T
    return {
        "agent__num_nodes": np.array(num_agents),
        "agent__av_index": np.array(num_agents - 1),
        "agent__valid_mask": valid,
        "agent__predict_mask": predict,
        "agent__id": np.array([str(i) for i in range(num_agents)]),
        "agent__type": rng.integers(0, 10, num_agents).astype(np.uint8),
        "agent__category": rng.integers(0, 4, num_agents).astype(np.uint8),
        "agent__position": position,
        "agent__heading": heads,
        "agent__velocity": velocity,
        "map_polygon__num_nodes": np.array(num_polygons),
        "map_polygon__position": np.pad(pl_pos, ((0, 0), (0, 1))),
        "map_polygon__orientation": pl_orient,
        "map_polygon__height": np.zeros(num_polygons, np.float32),
        "map_polygon__type": rng.integers(0, 4, num_polygons).astype(np.uint8),
        "map_polygon__is_intersection": rng.integers(0, 3, num_polygons).astype(np.uint8),
        "map_point__num_nodes": np.array(num_points),
        "map_point__position": np.pad(pt_pos, ((0, 0), (0, 1))).astype(np.float32),
        "map_point__orientation": np.repeat(pl_orient, pts_per_pl),
        "map_point__magnitude": np.full(num_points, 2.0, np.float32),
        "map_point__height": np.zeros(num_points, np.float32),
        "map_point__type": rng.integers(0, 17, num_points).astype(np.uint8),
        "map_point__side": rng.integers(0, 3, num_points).astype(np.uint8),
        "map_point__to__map_polygon__edge_index": np.stack(
            [np.arange(num_points), np.repeat(np.arange(num_polygons), pts_per_pl)]
        ).astype(np.int64),
        "map_polygon__to__map_polygon__edge_index": edges,
        "map_polygon__to__map_polygon__type": np.full(edges.shape[1], 2, np.uint8),
    }

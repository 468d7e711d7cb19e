"""Frame streams for the online predictor: a scenario replayed, or a synthetic dense drive."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from model.online.predictor import Frame
from model.variant import Variant
from pipeline.shards.scenario import ScenarioRecord


def record_frames(record: ScenarioRecord, last: int | None = None) -> Iterator[Frame]:
    """The scenario's steps 0..last (default: all its steps) as frames of the observed tracks."""
    end = record.num_steps if last is None else last + 1
    for step in range(end):
        rows = np.flatnonzero(record.observed[:, step])
        yield Frame(step=step, track_id=[str(t) for t in record.track_id[rows]],
                    agent_type=record.track_type[rows].astype(np.int64),
                    position=record.position[rows, step], heading=record.heading[rows, step],
                    velocity=record.velocity[rows, step])


def synthetic_map(rng: np.random.Generator, num_polygons: int, extent: float = 80.0,
                  points_per_polygon: int = 10) -> dict[str, np.ndarray]:
    """A random map of ``num_polygons`` straight lanes (centreline points only), chained."""
    pos = rng.uniform(-extent, extent, (num_polygons, 2)).astype(np.float32)
    orient = rng.uniform(-np.pi, np.pi, num_polygons).astype(np.float32)
    step = 2.0 * np.stack([np.cos(orient), np.sin(orient)], -1)  # [P, 2]
    pts = pos[:, None] + step[:, None] * np.arange(points_per_polygon)[None, :, None]
    num_pts = num_polygons * points_per_polygon
    z = np.zeros((num_pts, 1), np.float32)
    succ = np.arange(num_polygons - 1)
    return {
        "map_polygon__position": np.concatenate([pos, np.zeros((num_polygons, 1), np.float32)],
                                                1),
        "map_polygon__orientation": orient,
        "map_polygon__type": rng.integers(0, 4, num_polygons).astype(np.uint8),
        "map_polygon__is_intersection": rng.integers(0, 3, num_polygons).astype(np.uint8),
        "map_point__position": np.concatenate([pts.reshape(-1, 2), z], 1).astype(np.float32),
        "map_point__orientation": np.repeat(orient, points_per_polygon),
        "map_point__magnitude": np.full(num_pts, 2.0, np.float32),
        "map_point__type": np.full(num_pts, 16, np.uint8),
        "map_point__side": np.full(num_pts, 2, np.uint8),
        "map_point__to__map_polygon__edge_index": np.stack(
            [np.arange(num_pts), np.repeat(np.arange(num_polygons), points_per_polygon)]),
        "map_polygon__to__map_polygon__edge_index": np.stack([succ, succ + 1]),
        "map_polygon__to__map_polygon__type": np.full(num_polygons - 1, 2, np.uint8),
    }


def synthetic_drive(rng: np.random.Generator, num_agents: int, num_steps: int,
                    extent: float = 80.0, lifetime: tuple[int, int] | None = None,
                    drop: float = 0.0) -> Iterator[Frame]:
    """``num_agents`` agents moving at constant velocity, ``num_steps`` frames.

    With ``lifetime`` (min, max steps), each agent lives that long and is then replaced by a
    new track id, so tracks keep appearing and vanishing; ``drop`` is the chance that an
    observation is missing.
    """
    next_id = 0

    def spawn(count: int) -> tuple[np.ndarray, ...]:
        nonlocal next_id
        ids = np.arange(next_id, next_id + count)
        next_id += count
        start = rng.uniform(-extent, extent, (count, 2))
        head = rng.uniform(-np.pi, np.pi, count)
        speed = rng.uniform(0.0, 12.0, count)
        life = (rng.integers(lifetime[0], lifetime[1] + 1, count) if lifetime
                else np.full(count, num_steps + 1))
        return ids, start, head, speed, life

    ids, start, head, speed, life = spawn(num_agents)
    types = rng.integers(0, 5, num_agents)
    born = np.zeros(num_agents, np.int64)
    for step in range(num_steps):
        dead = step - born >= life
        if dead.any():
            n = int(dead.sum())
            ids[dead], start[dead], head[dead], speed[dead], life[dead] = spawn(n)
            born[dead] = step
        age = (step - born)[:, None]
        vel = speed[:, None] * np.stack([np.cos(head), np.sin(head)], -1)
        pos = start + vel * 0.1 * age
        seen = rng.random(num_agents) >= drop
        yield Frame(step=step, track_id=[str(i) for i in ids[seen]],
                    agent_type=types[seen], position=pos[seen].astype(np.float32),
                    heading=head[seen].astype(np.float32), velocity=vel[seen].astype(np.float32))


def dense_windows(variant: Variant, num_agents: int, num_polygons: int, seed: int = 0,
                  extent: float = 80.0) -> list[dict[str, np.ndarray]]:
    """The M windows of a synthetic scene of ``synthetic_drive`` and ``synthetic_map``, as
    ``cut_window`` cuts them (every agent observed at every step): the offline path's view
    of the dense scene ``bench-online`` streams. Agent 0 is the focal track, every tenth
    agent a scored one."""
    rng = np.random.default_rng(seed)
    map_features = synthetic_map(rng, num_polygons, extent)
    steps = variant.latest_step + variant.num_future_steps + 1
    frames = list(synthetic_drive(rng, num_agents, steps, extent))
    pos = np.stack([f.position for f in frames], 1)  # [A, S, 2]
    head = np.stack([f.heading for f in frames], 1)
    vel = np.stack([f.velocity for f in frames], 1)
    category = np.where(np.arange(num_agents) % 10 == 0, 2, 1).astype(np.uint8)
    category[0] = 3
    windows = []
    for current in variant.frame_steps:
        start, end = variant.window(current)
        span = end - start
        observed = np.ones((num_agents, span), bool)
        valid = observed.copy()
        valid[:, 0] = False
        predict = observed.copy()
        predict[:, :variant.num_historical_steps] = False
        windows.append({
            "agent__num_nodes": np.array(num_agents),
            "agent__av_index": np.array(num_agents - 1),
            "agent__valid_mask": valid,
            "agent__predict_mask": predict,
            "agent__id": np.array([str(i) for i in frames[0].track_id]),
            "agent__type": frames[0].agent_type.astype(np.uint8),
            "agent__category": category,
            "agent__position": np.pad(pos[:, start:end], ((0, 0), (0, 0), (0, 1))),
            "agent__heading": head[:, start:end],
            "agent__velocity": np.pad(vel[:, start:end], ((0, 0), (0, 0), (0, 1))),
            **map_features,
        })
    return windows

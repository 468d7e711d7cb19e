"""From true agent states to an AV2 scenario table: what the tracker saw, and how well.

Agents are tracked while they are within the AV's sensor range (and sometimes lose or pick up
their track early, as if occluded), so partial tracks become fragments. Categories follow AV2:
the focal track, scored tracks (fully observed movers near the AV), unscored tracks (other full
tracks and the AV itself) and fragments. Positions, headings and velocities get small
temporally correlated errors, like a real tracker's smoothed output. ``WorldParams`` sets
their scale and correlation time, adds a per-track heading error with a slow drift, can take
velocities from the recorded positions, and sets how often tracks are cut and who is scored.
"""

from __future__ import annotations

import json
import uuid

import numpy as np
import pyarrow as pa

from model.variant import BENCHMARK_OBSERVED, TOTAL_STEPS
from pipeline.synth.params import DEFAULT_WORLD, DT, WorldParams, ar1_noise, smooth_process
from pipeline.synth.traffic import World

FRAGMENT, UNSCORED, SCORED, FOCAL = 0, 1, 2, 3
DYNAMIC = ("vehicle", "pedestrian", "motorcyclist", "cyclist", "bus")
#: Shorter tracks are dropped, as in the AV2 fixtures (whose shortest track has 10 steps).
MIN_TRACK_STEPS = 10
#: Fully observed movers this close to the AV at the last observed step are scored (m).
SCORED_RANGE = 40.0
STEP_NS = 100_000_000

#: Columns and types of an AV2 scenario parquet file, in file order.
SCHEMA = pa.schema([
    ("observed", pa.bool_()),
    ("track_id", pa.string()),
    ("object_type", pa.string()),
    ("object_category", pa.int64()),
    ("timestep", pa.int64()),
    ("position_x", pa.float64()),
    ("position_y", pa.float64()),
    ("heading", pa.float64()),
    ("velocity_x", pa.float64()),
    ("velocity_y", pa.float64()),
    ("scenario_id", pa.string()),
    ("start_timestamp", pa.float64()),
    ("end_timestamp", pa.float64()),
    ("num_timestamps", pa.int64()),
    ("focal_track_id", pa.string()),
    ("city", pa.string()),
    ("map_id", pa.uint64()),
    ("slice_id", pa.string()),
])

# (position, heading, velocity) error scales per object type: people wobble, boxes do not.
_NOISE = {"pedestrian": (0.05, 0.06, 0.08), "cyclist": (0.05, 0.03, 0.08),
          "motorcyclist": (0.05, 0.015, 0.06)}
_NOISE_DEFAULT = (0.04, 0.01, 0.05)


def _pandas_metadata(rows: int) -> bytes:
    """The ``pandas`` schema metadata AV2's files carry, so pandas rebuilds the same frame."""
    numpy_types = {"bool": "bool", "string": "object", "int64": "int64", "double": "float64",
                   "uint64": "uint64"}
    pandas_types = {"bool": "bool", "string": "unicode", "int64": "int64", "double": "float64",
                    "uint64": "uint64"}
    columns = [{"name": f.name, "field_name": f.name, "pandas_type": pandas_types[str(f.type)],
                "numpy_type": numpy_types[str(f.type)], "metadata": None} for f in SCHEMA]
    return json.dumps({
        "index_columns": [{"kind": "range", "name": None, "start": 0, "stop": rows, "step": 1}],
        "column_indexes": [], "columns": columns,
        "creator": {"library": "pyarrow", "version": pa.__version__},
    }).encode()


def noise_scales(world: World) -> np.ndarray:
    """Tracker error scales ``(A, 3)`` of each agent's position, heading and velocity: still
    objects jitter less, and their velocity is noise alone."""
    scales = np.array([_NOISE.get(k, _NOISE_DEFAULT) for k in world.kinds])
    scales[~world.moving] = scales[~world.moving] * [0.5, 0.5, 0.0] + [0.0, 0.0, 0.02]
    return scales


def tracked_runs(world: World, rng: np.random.Generator, occluded_share: float = 0.25
                 ) -> np.ndarray:
    """First and last tracked step ``(A, 2)`` of each agent (last < first: never tracked);
    ``occluded_share`` of them start late or end early."""
    av = world.positions[world.av]
    visible = (np.linalg.norm(world.positions - av[None], axis=-1) < world.sensor_range)
    visible &= world.present
    # Some tracks start late or end early, as behind occluders.
    occluded = rng.random(len(visible)) < occluded_share
    cut = rng.integers(10, TOTAL_STEPS - 10, len(visible))
    late = rng.random(len(visible)) < 0.5
    steps = np.arange(TOTAL_STEPS)
    visible &= ~(occluded & late)[:, None] | (steps[None, :] >= cut[:, None])
    visible &= ~(occluded & ~late)[:, None] | (steps[None, :] < cut[:, None])
    visible[[world.focal, world.av]] = True
    runs = np.zeros((len(visible), 2), dtype=int)
    runs[:, 1] = -1
    for a, row in enumerate(visible):
        # Keep the longest contiguous run: AV2 tracks have no gaps.
        padded = np.concatenate([[False], row, [False]])
        edges = np.flatnonzero(np.diff(padded.astype(int)))
        if len(edges):
            starts, ends = edges[0::2], edges[1::2]
            best = int(np.argmax(ends - starts))
            runs[a] = starts[best], ends[best] - 1
    return runs


def _categories(world: World, runs: np.ndarray, params: WorldParams) -> np.ndarray:
    full = (runs[:, 0] == 0) & (runs[:, 1] == TOTAL_STEPS - 1)
    dynamic = np.array([k in DYNAMIC for k in world.kinds])
    last = BENCHMARK_OBSERVED - 1
    density = params.density
    near = np.linalg.norm(world.positions[:, last] - world.positions[world.av, last],
                          axis=-1) < density.scored_range
    category = np.where(full & dynamic, UNSCORED, FRAGMENT)
    moves = world.moving | density.score_stationary
    category = np.where(full & dynamic & moves & near, SCORED, category)
    category[world.av] = UNSCORED
    category[world.focal] = FOCAL
    return category


def heading_errors(world: World, params: WorldParams, extra: np.random.Generator
                   ) -> np.ndarray:
    """Each agent's heading error ``(A, T)`` (rad): a constant bias and a slow drift, as a
    box's yaw is off its direction of motion by a few degrees for a whole track."""
    obs = params.observation
    shape = (len(world.kinds), TOTAL_STEPS)
    bias = np.radians(obs.heading_bias) * extra.normal(0.0, 1.0, (shape[0], 1))
    drift = smooth_process(extra, shape, np.radians(obs.heading_drift),
                           obs.heading_drift_time)
    return bias + drift


def track_table(world: World, scenario_id: str, city: str, rng: np.random.Generator,
                observed_only: bool, params: WorldParams = DEFAULT_WORLD,
                extra: np.random.Generator | None = None) -> tuple[pa.Table, dict[int, str]]:
    """The scenario's rows in AV2's layout: one block per track, sorted by track id (the AV's
    ``"AV"`` sorts last), steps in order; ``observed_only`` keeps the history (test split).
    ``extra`` (with non-default ``params``) draws what the default world does not. Also
    returns each tracked agent's track id."""
    runs = tracked_runs(world, rng, params.density.occluded)
    category = _categories(world, runs, params)
    if observed_only:
        runs[:, 1] = np.minimum(runs[:, 1], BENCHMARK_OBSERVED - 1)
    keep = (runs[:, 1] - runs[:, 0] + 1 >= MIN_TRACK_STEPS) | (category >= UNSCORED)
    keep &= runs[:, 1] >= runs[:, 0]
    agents = [a for a in np.flatnonzero(keep) if a != world.av]
    # Six-digit ids in increasing order keep the string sort equal to the numeric one.
    ids = 100_000 + np.cumsum(rng.integers(1, 400, len(agents))) + int(rng.integers(0, 400_000))
    names = {a: str(i) for a, i in zip(agents, ids, strict=True)}
    names[world.av] = "AV"
    order = sorted(names, key=names.get)

    obs = params.observation
    scales = noise_scales(world) * obs.noise_scale
    noise = ar1_noise(rng, (len(world.kinds), 5, TOTAL_STEPS), obs.noise_rho)  # x, y, h, vx, vy
    errors = None
    if obs.heading_bias > 0 or obs.heading_drift > 0:
        errors = heading_errors(world, params, extra)
    fields = ("track", "type", "cat", "t", "x", "y", "h", "vx", "vy")
    columns: dict[str, list[np.ndarray]] = {k: [] for k in fields}
    for a in order:
        t = np.arange(runs[a, 0], runs[a, 1] + 1)
        kind = world.kinds[a]
        sp, sh, sv = scales[a]
        pos = world.positions[a, t] + sp * noise[a, :2, t]
        if not obs.velocity_from_positions:
            vel = world.velocities[a, t] + sv * noise[a, 3:, t]
        else:
            vel = np.gradient(pos, DT, axis=0) if len(t) > 1 else np.zeros_like(pos)
        true_heading = world.headings[a, t]
        if errors is not None and kind in DYNAMIC:
            true_heading = true_heading + errors[a, t]
        head = np.angle(np.exp(1j * (true_heading + sh * noise[a, 2, t])))
        columns["track"].append(np.full(len(t), names[a], dtype=object))
        columns["type"].append(np.full(len(t), kind, dtype=object))
        columns["cat"].append(np.full(len(t), category[a]))
        columns["t"].append(t)
        columns["x"].append(pos[:, 0])
        columns["y"].append(pos[:, 1])
        columns["h"].append(head)
        columns["vx"].append(vel[:, 0])
        columns["vy"].append(vel[:, 1])
    flat = {k: np.concatenate(v) for k, v in columns.items()}
    rows = len(flat["t"])
    start_ns = int(rng.integers(315_000_000_000_000_000, 317_000_000_000_000_000))
    slice_id = str(_uuid_from(rng))
    data = [
        pa.array(flat["t"] < BENCHMARK_OBSERVED, pa.bool_()),
        pa.array(flat["track"], pa.string()),
        pa.array(flat["type"], pa.string()),
        pa.array(flat["cat"], pa.int64()),
        pa.array(flat["t"], pa.int64()),
        pa.array(flat["x"], pa.float64()),
        pa.array(flat["y"], pa.float64()),
        pa.array(flat["h"], pa.float64()),
        pa.array(flat["vx"], pa.float64()),
        pa.array(flat["vy"], pa.float64()),
        pa.array([scenario_id] * rows, pa.string()),
        pa.array(np.full(rows, float(start_ns))),
        pa.array(np.full(rows, float(start_ns + (TOTAL_STEPS - 1) * STEP_NS))),
        pa.array(np.full(rows, TOTAL_STEPS), pa.int64()),
        pa.array([names[world.focal]] * rows, pa.string()),
        pa.array([city] * rows, pa.string()),
        pa.array(np.full(rows, int(rng.integers(10_000, 100_000)), dtype=np.uint64)),
        pa.array([slice_id] * rows, pa.string()),
    ]
    schema = SCHEMA.with_metadata({"pandas": _pandas_metadata(rows)})
    return pa.Table.from_arrays(data, schema=schema), names


def _uuid_from(rng: np.random.Generator) -> str:
    """A version-4 UUID string drawn from ``rng`` (deterministic, unlike uuid.uuid4)."""
    return str(uuid.UUID(bytes=rng.bytes(16), version=4))

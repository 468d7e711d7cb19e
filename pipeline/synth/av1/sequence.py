"""One synthetic AV1 sequence from (seed, split, index): traffic on a city tile, cut to 5 s.

The AV2 simulation (``pipeline.synth.traffic``) records 110 steps whose focal decision (a turn
at the junction, or a lane change on a plain road) starts 0.3 s or more after step 50. AV1's
window is 50 steps, 20 observed and 30 future: it is cut out of the 110 so that the decision
starts ``DECISION_DELAY`` steps after its observed history, which keeps the future
multi-modal. The AGENT is the simulation's focal vehicle, the AV its AV; every other agent the
AV's tracker saw in the window is an OTHERS track (AV1 gives no finer object types).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from model.variant import TOTAL_STEPS as AV2_STEPS
from pipeline.av1 import schema
from pipeline.synth.av1.city import CITY_NAMES, num_tiles, tile_network
from pipeline.synth.params import ar1_noise
from pipeline.synth.roads import RoadNetwork
from pipeline.synth.scenario import sample_world
from pipeline.synth.tracks import noise_scales, tracked_runs
from pipeline.synth.traffic import World

#: The AV1 splits in the order of the ``--train/--val/--test`` counts and of the seed streams.
SPLITS: tuple[str, ...] = tuple(schema.SPLITS)  # train, val, test_obs
#: Tag of the sequence streams in the world's SeedSequence (``city.CITY_STREAM`` is 1).
SEQUENCE_STREAM = 2
#: The focal decision starts this many steps after the observed history (uniform; the window
#: leaves the decision at least 15 future steps to show).
DECISION_DELAY = (3, 15)
#: Range of the first TIMESTAMP (s), as AV1's (GPS seconds of 2019-2020).
START_TIME = (315_966_000.0, 315_990_000.0)
#: Sweep-time jitter (s, normal, clipped at three times this): AV1's LiDAR sweeps are only
#: roughly 0.1 s apart. Far inside the reader's 10 Hz tolerance.
SWEEP_JITTER = 0.002
#: Track ids are zero-padded numbers in UUID form, as in AV1's files (the AV's is all zeros).
_TRACK_ID = "00000000-0000-0000-0000-{:012d}"


@dataclass
class Av1Synthetic:
    """A generated sequence: its CSV table and what it was made of."""

    seq_id: int
    split: str
    city: str
    table: pa.Table  # schema.COLUMNS, one row per (track, step), sweep by sweep
    network: RoadNetwork  # the tile it was simulated on
    world: World  # the simulation's 110 recorded steps
    window: int  # the world step of the sequence's step 0


def _split_index(split: str) -> int:
    if split not in SPLITS:
        raise ValueError(f"unknown AV1 split {split!r} (AV1 has {', '.join(SPLITS)})")
    return SPLITS.index(split)


def seq_id(split: str, index: int) -> int:
    """The sequence's integer id: splits interleaved (train 1, 4, 7, ...; val 2, 5, ...;
    test_obs 3, 6, ...) so that ids are unique across splits whatever their sizes."""
    return len(SPLITS) * index + _split_index(split) + 1


def sequence_rng(seed: int, split: str, index: int) -> np.random.Generator:
    """The sequence's own random stream, independent of every other's and of the cities'."""
    return np.random.default_rng(np.random.SeedSequence(
        [seed, SEQUENCE_STREAM, _split_index(split), index]))


def window_start(world: World, rng: np.random.Generator) -> int:
    """The world step where the 50-step window starts: its decision lies ``DECISION_DELAY``
    steps after the window's observed history (the earliest delay when the world ends too
    soon for a later one)."""
    delay = int(rng.integers(DECISION_DELAY[0], DECISION_DELAY[1] + 1))
    start = world.decision_step - schema.OBSERVED_STEPS - delay
    return int(np.clip(start, 0, AV2_STEPS - schema.TOTAL_STEPS))


def _timestamps(rng: np.random.Generator) -> np.ndarray:
    """[50] sweep times (s) 0.1 s apart, jittered, rounded to 10 microseconds."""
    t0 = rng.uniform(*START_TIME)
    jitter = np.clip(rng.normal(0.0, SWEEP_JITTER, schema.TOTAL_STEPS), -3 * SWEEP_JITTER,
                     3 * SWEEP_JITTER)
    return np.round(t0 + schema.STEP_SECONDS * np.arange(schema.TOTAL_STEPS) + jitter, 5)


def track_rows(world: World, start: int, city: str, rng: np.random.Generator,
               num_steps: int) -> pa.Table:
    """The CSV rows of the window ``start .. start + 50`` (its first ``num_steps`` steps).

    Tracks are the AV2 tracker's runs (``tracks.tracked_runs``: within the AV's sensor range,
    some cut short as if occluded) cut to the window; positions carry its correlated noise.
    Rows come sweep by sweep, the OTHERS in track-id order, then the AGENT, then the AV.
    """
    steps = schema.TOTAL_STEPS
    runs = tracked_runs(world, rng) - start
    first = np.maximum(runs[:, 0], 0)
    last = np.minimum(runs[:, 1], num_steps - 1)
    noise = ar1_noise(rng, (len(world.kinds), 2, steps))  # x, y
    scale = noise_scales(world)[:, 0]
    others = [a for a in range(len(world.kinds))
              if a not in (world.focal, world.av) and last[a] >= first[a]]
    numbers = np.cumsum(rng.integers(1, 400, len(others) + 1)) + int(rng.integers(1, 20_000))
    names = {a: _TRACK_ID.format(n) for a, n in zip(others, numbers[:-1], strict=True)}
    names[world.focal] = _TRACK_ID.format(int(numbers[-1]))
    names[world.av] = schema.AV_TRACK_ID
    order = [*others, world.focal, world.av]
    kinds = {a: schema.OTHERS_TYPE for a in others}
    kinds[world.focal], kinds[world.av] = schema.FOCAL_TYPE, schema.AV_TYPE
    first[[world.focal, world.av]] = 0
    last[[world.focal, world.av]] = num_steps - 1

    rows = np.array(order)  # [N] the agent of each track
    t = np.arange(steps)[None, :]
    present = (t >= first[rows, None]) & (t <= last[rows, None])  # [N, 50]
    step, track = np.nonzero(present.T)  # sweep by sweep, tracks in ``order`` within one
    agent = rows[track]
    # noise[agent, :, step] is [R, 2]: the two index arrays broadcast to the front.
    xy = world.positions[agent, start + step] + scale[agent, None] * noise[agent, :, step]
    times = _timestamps(rng)
    return pa.table({
        "TIMESTAMP": pa.array(times[step], pa.float64()),
        "TRACK_ID": pa.array([names[a] for a in order], pa.string()).take(track),
        "OBJECT_TYPE": pa.array([kinds[a] for a in order], pa.string()).take(track),
        "X": pa.array(xy[:, 0], pa.float64()),
        "Y": pa.array(xy[:, 1], pa.float64()),
        "CITY_NAME": pa.array([city] * len(step), pa.string()),
    })


def generate(seed: int, split: str, index: int) -> Av1Synthetic:
    """Sequence ``index`` of ``split``; test_obs keeps only the 20 observed steps."""
    rng = sequence_rng(seed, split, index)
    city = CITY_NAMES[int(rng.integers(len(CITY_NAMES)))]
    net, world = sample_world(
        rng, lambda r: tile_network(seed, city, int(r.integers(num_tiles()))))
    start = window_start(world, rng)
    table = track_rows(world, start, city, rng, schema.SPLITS[split].num_steps)
    return Av1Synthetic(seq_id(split, index), split, city, table, net, world, start)

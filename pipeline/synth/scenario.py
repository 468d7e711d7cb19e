"""One synthetic scenario from (seed, split, index): road network, traffic, tracks, map."""

from __future__ import annotations

import uuid
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from pipeline.synth.mapfile import map_archive
from pipeline.synth.params import DEFAULT_WORLD, WorldParams, behaviour_rng
from pipeline.synth.roads import RoadNetwork, build_network
from pipeline.synth.tracks import track_table
from pipeline.synth.traffic import PlanError, World, simulate

SPLITS = ("train", "val", "test")
#: Real AV2 city names; the synthetic cities differ only in name.
CITIES = ("austin", "dearborn", "miami", "palo-alto", "pittsburgh", "washington-dc")
#: Namespace of the scenario UUIDs (uuid5 of "seed/split/index").
NAMESPACE = uuid.UUID("6f1f5b52-7d4e-5c8e-9a53-1c3b2f0e4a71")
#: The map covers this much beyond the sensor range around the AV's (and focal's) path (m),
#: so that every tracked agent stands on mapped ground.
MAP_MARGIN = 40.0
_TRAFFIC_TRIES, _NETWORK_TRIES = 4, 25


@dataclass
class Scenario:
    """A generated scenario: its AV2 table and map text, plus what was generated."""

    scenario_id: str
    table: pa.Table
    map_json: str
    network: RoadNetwork
    world: World
    behaviour: dict[str, dict[str, list[int]]] | None = None  # track id -> its intent events


def scenario_id(seed: int, split: str, index: int) -> str:
    """The scenario's UUID, a pure function of the seed, split and index."""
    return str(uuid.uuid5(NAMESPACE, f"{seed}/{split}/{index}"))


def scenario_rng(seed: int, split: str, index: int) -> np.random.Generator:
    """The scenario's own random stream, independent of every other scenario's."""
    return np.random.default_rng(np.random.SeedSequence([seed, SPLITS.index(split), index]))


def sample_world(rng: np.random.Generator,
                 build: Callable[[np.random.Generator], RoadNetwork] = build_network,
                 params: WorldParams = DEFAULT_WORLD, extra: np.random.Generator | None = None
                 ) -> tuple[RoadNetwork, World]:
    """A road network from ``build`` and traffic whose focal decision lies in the future
    (resampling the traffic, then the network, until one does)."""
    for _ in range(_NETWORK_TRIES):
        net = build(rng)
        for _ in range(_TRAFFIC_TRIES):
            try:
                return net, simulate(net, rng, params, extra)
            except PlanError:
                continue
    raise RuntimeError("no usable scenario after many draws")


def generate(seed: int, split: str, index: int, params: WorldParams = DEFAULT_WORLD
             ) -> Scenario:
    """Scenario ``index`` of ``split``; the test split keeps only the observed history."""
    rng = scenario_rng(seed, split, index)
    extra = None if params.is_default else behaviour_rng(seed, SPLITS.index(split), index)
    sid = scenario_id(seed, split, index)
    net, world = sample_world(rng, build_network, params, extra)
    city = CITIES[int(rng.integers(len(CITIES)))]
    table, names = track_table(world, sid, city, rng, split == "test", params, extra)
    anchors = np.concatenate([world.positions[world.av, ::5], world.positions[world.focal, ::5]])
    text = map_archive(net, anchors, world.sensor_range + MAP_MARGIN)
    # Which tracked agents changed their minds, and when: the files alone cannot say.
    behaviour = None if params.is_default else {
        names[a]: events for a, events in world.events.items() if a in names}
    return Scenario(sid, table, text, net, world, behaviour)

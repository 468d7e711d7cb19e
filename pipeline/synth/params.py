"""What a synthetic world is made of besides its seed: how agents change their minds, how the
tracker sees them, and how crowded a scene is.

``WorldParams()`` is the world every study so far was measured on (v1, v2, v3): its draws
come from the scenario's own stream exactly as before, and every behaviour added since draws
from a second stream (``behaviour_rng``) only when it is switched on, so the default world stays
value for value what it was (``tests/pipeline/synth/test_default_world.py``). Presets are named
parameter sets (``tempens synth --world``); each field is also an option of ``tempens synth``.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np
from scipy.signal import lfilter

DT = 0.1  # s per step, AV2's 10 Hz
#: The tracker noise's AR(1) coefficient per step in the default world.
DEFAULT_NOISE_RHO = 0.92


@dataclass(frozen=True)
class Intent:
    """Behaviour that changes while a scenario runs (all off by default)."""

    speed_drift: float = field(default=0.0, metadata={
        "help": "std of each mover's desired-speed factor, an Ornstein-Uhlenbeck process "
                "about 1 (0: a constant desired speed)"})
    speed_drift_time: float = field(default=8.0, metadata={
        "help": "correlation time of the desired-speed drift (s)"})
    abort_lane_change: float = field(default=0.0, metadata={
        "help": "share of the other movers' lane changes that turn back part-way"})
    late_decision: float = field(default=0.0, metadata={
        "help": "share of junction movers that first head for another exit of their lane "
                "and switch to their own at a random time (at the latest 10 m before the "
                "junction)"})
    stop_and_go: float = field(default=0.0, metadata={
        "help": "share of movers that brake to a stop for an unseen cause and drive on "
                "after 1-5 s, once during the simulation"})


@dataclass(frozen=True)
class Observation:
    """How agents move about their lane and how the tracker records them."""

    wander: float = field(default=0.0, metadata={
        "help": "std of a vehicle's lateral offset from its lane centre (m), a smooth "
                "process in distance travelled"})
    wander_length: float = field(default=50.0, metadata={
        "help": "correlation length of each of the lateral wander's three smoothing stages "
                "(m travelled: a car that stands does not drift)"})
    heading_bias: float = field(default=0.0, metadata={
        "help": "std of a track's constant heading error (degrees)"})
    heading_drift: float = field(default=0.0, metadata={
        "help": "std of a slow drift of a track's heading error (degrees)"})
    heading_drift_time: float = field(default=5.0, metadata={
        "help": "correlation time of each of the heading drift's three smoothing stages (s)"})
    noise_scale: float = field(default=1.0, metadata={
        "help": "multiplies the tracker's position, heading and velocity noise"})
    noise_time: float = field(default=-DT / math.log(DEFAULT_NOISE_RHO), metadata={
        "help": "correlation time of the tracker noise (s)"})
    velocity_from_positions: bool = field(default=False, metadata={
        "help": "velocities are finite differences of the recorded positions (as in the "
                "real fixtures converted from 3D tracks) instead of noisy true velocities"})

    @property
    def noise_rho(self) -> float:
        """The tracker noise's AR(1) coefficient per step."""
        default = Observation.__dataclass_fields__["noise_time"].default
        # The default world's coefficient exactly: exp(-DT / time) differs in the last bit.
        return DEFAULT_NOISE_RHO if self.noise_time == default else math.exp(
            -DT / self.noise_time)


@dataclass(frozen=True)
class Density:
    """How many agents a scene holds and which of them are tracked and scored."""

    movers: int = field(default=40, metadata={"help": "most vehicles spawned in a scene"})
    mean_gap: tuple[float, float] = field(default=(6.0, 30.0), metadata={
        "help": "range of a scene's mean gap between spawned vehicles in a lane (m)"})
    pedestrians: tuple[int, int] = field(default=(3, 20), metadata={
        "help": "fewest and most pedestrians in a scene"})
    standing: float = field(default=0.2, metadata={
        "help": "share of pedestrians who stand where their walk starts"})
    parked: int = field(default=12, metadata={"help": "most parked cars in a scene"})
    parking_reach: float = field(default=120.0, metadata={
        "help": "parked cars line a kerb this far from the junction (m)"})
    sensor_range: tuple[float, float] = field(default=(50.0, 90.0), metadata={
        "help": "range of a scene's tracking range about the AV (m)"})
    statics: int = field(default=12, metadata={"help": "most static objects in a scene"})
    occluded: float = field(default=0.25, metadata={
        "help": "share of agents whose track starts late or ends early, as behind an "
                "occluder (births and deaths inside the window)"})
    scored_range: float = field(default=40.0, metadata={
        "help": "fully observed agents this close to the AV are scored (m)"})
    score_stationary: bool = field(default=False, metadata={
        "help": "score fully observed agents that do not move (parked cars, waiting "
                "pedestrians), as AV2 does"})


GROUPS = {"intent": Intent, "observation": Observation, "density": Density}


@dataclass(frozen=True)
class WorldParams:
    """A world's behaviour, observation and density (the default: v1-v3's world)."""

    intent: Intent = Intent()
    observation: Observation = Observation()
    density: Density = Density()

    @property
    def is_default(self) -> bool:
        return self == WorldParams()

    def record(self) -> dict:
        """What ``synth.json`` keeps: every field, by group, as JSON reads it back (pairs
        as lists), so that a record compares equal to the file's."""
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_record(cls, record: dict) -> WorldParams:
        return cls(**{name: group(**{k: tuple(v) if isinstance(v, list) else v
                                     for k, v in record[name].items()})
                      for name, group in GROUPS.items()})

    def with_options(self, options: dict[str, object]) -> WorldParams:
        """These parameters with the fields named in ``options`` (field name -> value, None
        meaning unchanged) replaced."""
        groups = {}
        for name, group in GROUPS.items():
            current = getattr(self, name)
            changed = {f.name: options[f.name] for f in fields(group)
                       if options.get(f.name) is not None}
            groups[name] = replace(current, **changed)
        return WorldParams(**groups)


def check(params: WorldParams) -> None:
    """Raise ValueError naming the option of the first field out of its range."""
    def bad(name: str, why: str) -> ValueError:
        return ValueError(f"--{name.replace('_', '-')} {why}")

    for name in ("abort_lane_change", "late_decision", "stop_and_go"):
        if not 0.0 <= getattr(params.intent, name) <= 1.0:
            raise bad(name, "must be a share in [0, 1]")
    for name in ("occluded", "standing"):
        if not 0.0 <= getattr(params.density, name) <= 1.0:
            raise bad(name, "must be a share in [0, 1]")
    for group in (params.intent, params.observation):
        for f in fields(group):
            value = getattr(group, f.name)
            if f.name.endswith(("_time", "_length")) and not value > 0:
                raise bad(f.name, f"must be > 0 s, got {value}")
            elif isinstance(value, float) and value < 0:
                raise bad(f.name, f"must be >= 0, got {value}")
    density = params.density
    lo, hi = density.pedestrians
    if not 0 <= lo <= hi:
        raise bad("pedestrians", f"must be two counts 0 <= fewest <= most, got {lo} {hi}")
    for name in ("mean_gap", "sensor_range"):
        low, high = getattr(density, name)
        if not 0 < low <= high:
            raise bad(name, f"must be 0 < low <= high, got {low} {high}")
    if density.parking_reach <= 0:
        raise bad("parking_reach", "must be > 0 m")
    for name in ("movers", "parked", "statics"):
        if getattr(density, name) < 0:
            raise bad(name, "must be >= 0")
    if density.movers < 2:
        raise bad("movers", "must be >= 2 (the focal and the vehicle behind it)")
    if density.scored_range <= 0:
        raise bad("scored_range", "must be > 0 m")


DEFAULT_WORLD = WorldParams()
#: Calibrated on ``../shared/av2-fixtures`` with ``tempens synth-report`` (docs/synth-world.md):
#: the tracker and scene figures inside their bands. The intent rates are chosen, not
#: measured: four real scenes cannot say how often a driver changes its mind.
AV2_LIKE = WorldParams(
    Intent(speed_drift=0.1, abort_lane_change=0.3, late_decision=0.3, stop_and_go=0.3),
    Observation(wander=0.8, wander_length=12.0, heading_bias=1.6, heading_drift=3.5,
                heading_drift_time=1.0, noise_scale=0.06, velocity_from_positions=True),
    Density(movers=100, mean_gap=(3.0, 12.0), pedestrians=(10, 40), standing=0.85, parked=120,
            parking_reach=400.0, statics=30, sensor_range=(80.0, 120.0), occluded=0.4,
            scored_range=70.0, score_stationary=True))
#: Named worlds (``tempens synth --world``).
PRESETS: dict[str, WorldParams] = {"default": DEFAULT_WORLD, "av2-like": AV2_LIKE}


def add_world_arguments(parser: argparse.ArgumentParser) -> None:
    """``--world PRESET`` and one option per field, which overrides the preset's value."""
    parser.add_argument("--world", choices=sorted(PRESETS), default="default",
                        help="named world parameters (default: the world of studies v1-v3)")
    for group in GROUPS.values():
        for f in fields(group):
            option = "--" + f.name.replace("_", "-")
            default = f.default
            shown = " ".join(f"{v:g}" for v in default) if isinstance(default, tuple) else (
                f"{default:g}" if isinstance(default, float) else default)
            extra = {"help": f"{f.metadata['help']} (default world: {shown})", "default": None}
            if isinstance(default, bool):
                parser.add_argument(option, action=argparse.BooleanOptionalAction, **extra)
            elif isinstance(default, tuple):
                parser.add_argument(option, type=type(default[0]), nargs=2, **extra)
            else:
                parser.add_argument(option, type=type(default), **extra)


def world_from_args(args: argparse.Namespace) -> WorldParams:
    """The preset of ``--world`` with the options given on the command line (checked)."""
    options = {f.name: getattr(args, f.name) for group in GROUPS.values()
               for f in fields(group)}
    options = {k: tuple(v) if isinstance(v, list) else v for k, v in options.items()}
    params = PRESETS[args.world].with_options(options)
    check(params)
    return params


def behaviour_rng(seed: int, split_index: int, index: int) -> np.random.Generator:
    """The second stream of a scenario: every draw a non-default parameter makes."""
    return np.random.default_rng(np.random.SeedSequence([seed, split_index, index, 1]))


def ar1_noise(rng: np.random.Generator, shape: tuple[int, ...], rho: float = DEFAULT_NOISE_RHO
              ) -> np.ndarray:
    """Stationary AR(1) noise ``shape`` (last axis time) of unit marginal std."""
    e = rng.normal(0.0, 1.0, shape)
    gain = np.sqrt(1 - rho ** 2)
    # y[t] = rho y[t-1] + gain e[t], started at y[0] = e[0] through the filter state.
    return lfilter([gain], [1.0, -rho], e, axis=-1, zi=(1 - gain) * e[..., :1])[0]


def ou_process(rng: np.random.Generator, shape: tuple[int, ...], std: float, time: float,
               step: float = DT) -> np.ndarray:
    """Stationary Ornstein-Uhlenbeck samples ``shape`` (last axis: one per ``step``) of
    marginal std ``std`` and correlation ``time`` (in the unit of ``step``: s, or m)."""
    return std * ar1_noise(rng, shape, math.exp(-step / time))


def smooth_process(rng: np.random.Generator, shape: tuple[int, ...], std: float,
                   time: float, step: float = DT, stages: int = 3) -> np.ndarray:
    """A smooth stationary process ``shape`` (last axis: one per ``step``) of marginal std
    ``std``: white noise through ``stages`` first-order filters of correlation ``time``
    each. A lane offset and a heading error have smooth rates (a car's heading is the
    offset's slope); a plain OU process has no rate, and an 11-step fit reads its roughness
    as tracker noise."""
    rho = math.exp(-step / time)
    gain = math.sqrt(1 - rho ** 2)
    burn = int(math.ceil(10 * time / step))  # the filters forget their start
    x = rng.normal(0.0, 1.0, (*shape[:-1], shape[-1] + burn))
    impulse = np.zeros(burn + shape[-1])
    impulse[0] = 1.0
    for _ in range(stages):
        x = lfilter([gain], [1.0, -rho], x, axis=-1)
        impulse = lfilter([gain], [1.0, -rho], impulse)
    return std * x[..., burn:] / math.sqrt(float(np.sum(impulse ** 2)))

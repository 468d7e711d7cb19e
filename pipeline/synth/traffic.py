"""Agents in a road network: routes, car following, signals, pedestrians, parked cars.

Vehicles, buses, motorcyclists and cyclists ("movers") each follow a fixed path through the lane
graph (a random left/straight/right choice at the junction, sometimes a lane change) and choose
their acceleration with the Intelligent Driver Model. Their desired speed drops ahead of curves
(a lateral-acceleration limit, reached with comfortable braking), and their leaders are whatever
lies on their own path ahead: another mover, a pedestrian on a crosswalk, a red light's stop
line, or the gap a left turner waits for in oncoming traffic. Pedestrians walk along sidewalks
and across crosswalks without reacting; parked cars and static objects do not move.

The focal vehicle is planned first: a uniformly drawn turn (or, on a plain road, a lane change
to either side), a start timed to reach it mid-simulation, and a signal phase that lets it
through (or makes it wait briefly). The simulation runs longer than a scenario, and the recorded
110 steps are the window that puts the start of the decision 0.3-3 s into the predicted future.

``WorldParams`` switches on what the default world lacks (``pipeline.synth.params``): a drifting
desired speed, lane changes turned back part-way, a junction exit chosen late, stops for an
unseen cause, lateral wander about the lane centre, and denser scenes. Their draws come from a
second stream, so a world without them is the default one exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from model.variant import BENCHMARK_OBSERVED, TOTAL_STEPS
from pipeline.synth.geometry import chaikin, headings, resample, smoothstep, unit
from pipeline.synth.params import DEFAULT_WORLD, DT, WorldParams, ou_process, smooth_process
from pipeline.synth.roads import DENSE_SPACING as DS
from pipeline.synth.roads import INBOUND, OUTBOUND, TURNS, Arm, Connector, RoadNetwork

#: Simulated steps before the earliest recorded window, so that spawn states settle.
WARMUP = 20
#: Extra simulated steps: the recorded window slides by up to this much so that the focal's
#: decision lands where it was planned, however long red lights and leaders delayed it.
SLACK = 50
STEPS = WARMUP + TOTAL_STEPS + SLACK
#: The focal's decision starts this many steps after the observed history (uniform).
DECISION_DELAY = (3, 30)
#: Leader search along each mover's own path: LOOK_COUNT samples LOOK_STEP metres apart.
LOOK_STEP, LOOK_COUNT = 2.0, 25
#: An obstacle this close to a mover's path (m) blocks it: less than half a lane width plus
#: the sample spacing, so neighbouring lanes and bike lanes never block.
BLOCK_RADIUS = 1.8
CLEARANCE = 2.5  # all-red time between signal phases (s)
TURN_CODES = {"left": 1, "straight": 2, "right": 3}


@dataclass
class Plan:
    """A mover's route: starting arm, side, lane slot and arm coordinate ``s``; an optional
    lane change to slot ``change_to`` between arm coordinates ``change_at`` (travel order);
    an optional junction ``connector`` (inbound starts only); ``abort``, a lane change that
    turns back after this share of the way; ``first_connector``, the exit a mover heads for
    until it decides on ``connector``."""

    arm: int
    side: int
    slot: int
    s: float
    change_to: int | None = None
    change_at: tuple[float, float] = (0.0, 0.0)
    connector: Connector | None = None
    abort: float | None = None
    first_connector: Connector | None = None


@dataclass
class Driver:
    """Per-mover constants: object type, size and IDM parameters."""

    kind: str
    length: float
    v0: float
    headway: float
    jam_gap: float
    a_max: float
    b_comf: float
    a_lat: float


@dataclass
class Path:
    """A mover's path ``(P, 2)`` at uniform DS spacing and where its junction lane lies."""

    points: np.ndarray
    s_connector: float  # path arc length where the junction lane starts (inf without one)
    s_exit: float  # ... and where it ends
    s_change: tuple[float, float]  # path arc lengths of the lane change (nan without one)


@dataclass
class World:
    """Every agent's true state over the TOTAL_STEPS recorded steps.

    ``positions`` ``(A, T, 2)``, ``headings`` ``(A, T)``, ``velocities`` ``(A, T, 2)``,
    ``present`` ``(A, T)`` (false once a mover has driven off the end of the map), ``kinds``
    the AV2 object types, ``moving`` whether the agent ever moves; ``focal`` and ``av`` index
    the two special agents and ``manoeuvre`` is the focal's planned decision, which starts to
    show at recorded step ``decision_step`` (``BENCHMARK_OBSERVED + DECISION_DELAY[0]`` or
    later).
    """

    positions: np.ndarray
    headings: np.ndarray
    velocities: np.ndarray
    present: np.ndarray
    kinds: list[str]
    moving: np.ndarray
    focal: int
    av: int
    manoeuvre: str
    sensor_range: float
    decision_step: int
    #: agent -> what changed in its mind and when, in recorded steps (``intent_events``);
    #: empty in the default world
    events: dict[int, dict[str, list[int]]] = field(default_factory=dict)


class PlanError(RuntimeError):
    """The sampled traffic did not put the focal decision in the future; resample."""


def _driver(rng: np.random.Generator, kind: str, limit: float) -> Driver:
    if kind == "cyclist":
        return Driver(kind, 1.8, rng.uniform(3.5, 6.5), rng.uniform(1.2, 2.0), 1.5,
                      rng.uniform(0.8, 1.2), 1.5, 1.5)
    if kind == "bus":
        return Driver(kind, rng.uniform(11.0, 13.0), limit * rng.uniform(0.7, 0.85), 1.8, 3.0,
                      1.0, 1.5, 1.5)
    size = 2.2 if kind == "motorcyclist" else rng.uniform(4.2, 5.3)
    return Driver(kind, size, limit * rng.uniform(0.85, 1.08), rng.uniform(1.0, 1.8),
                  rng.uniform(1.5, 3.0), rng.uniform(1.3, 2.2), rng.uniform(1.5, 2.5),
                  rng.uniform(1.8, 3.0))


def _leg(arm: Arm, s_from: float, s_to: float, offset_a: float, offset_b: float,
         change_at: tuple[float, float] | None, abort: float | None = None) -> np.ndarray:
    """Points ``(K, 2)`` along ``arm`` from ``s_from`` to ``s_to``, blending from lateral
    ``offset_a`` to ``offset_b`` over ``change_at`` (arm coordinates in travel order), or,
    with ``abort``, out to that share of the way at the middle and back."""
    step = DS if s_to >= s_from else -DS
    s = np.append(np.arange(s_from, s_to, step), s_to)
    if change_at is None:
        offset = np.full(len(s), offset_a)
    else:
        c0, c1 = change_at
        u = (s - c0) / (c1 - c0)
        share = smoothstep(u) if abort is None else abort * smoothstep(1 - np.abs(2 * u - 1))
        offset = offset_a + (offset_b - offset_a) * share
    return arm.at(s, offset)


def build_path(net: RoadNetwork, plan: Plan) -> Path:
    """The dense path of ``plan``: the starting arm, then the junction lane and exit arm."""
    arm = net.arms[plan.arm]
    offset_a = arm.slot(plan.side, plan.slot).offset
    offset_b = offset_a if plan.change_to is None else arm.slot(plan.side, plan.change_to).offset
    change = None if plan.change_to is None else plan.change_at
    end = 0.0 if plan.side == INBOUND else arm.length
    legs = [_leg(arm, plan.s, end, offset_a, offset_b, change, plan.abort)]
    s_connector = s_exit = np.inf
    if plan.connector is not None:
        conn = plan.connector
        out_arm = net.arms[conn.arm_out]
        legs.append(net.lanes[conn.lane_id].center[1:])
        legs.append(_leg(out_arm, 0.0, out_arm.length, out_arm.slot(OUTBOUND, conn.slot_out).offset,
                         0.0, None)[1:])
        first = np.linalg.norm(np.diff(legs[0], axis=0), axis=1).sum()
        junction = np.linalg.norm(np.diff(np.concatenate([legs[0][-1:], legs[1]]), axis=0),
                                  axis=1).sum()
        s_connector, s_exit = float(first), float(first + junction)
    s_change = (np.nan, np.nan)
    if change is not None:
        s_change = (abs(change[0] - plan.s), abs(change[1] - plan.s))
    return Path(resample(np.concatenate(legs), DS), s_connector, s_exit, s_change)


def speed_limits(points: np.ndarray, v0: float, a_lat: float, b_comf: float) -> np.ndarray:
    """Highest speed ``(P,)`` at each path point: ``v0``, the lateral-acceleration limit of
    the curvature ahead, and comfortable braking towards the slowest point ahead."""
    psi = np.unwrap(headings(points))
    kappa = np.abs(np.gradient(psi, DS))
    kappa = np.convolve(np.pad(kappa, 3, mode="edge"), np.ones(7) / 7, mode="valid")
    v_curve = np.minimum(v0, np.sqrt(a_lat / np.maximum(kappa, 1e-6)))
    s = np.arange(len(points)) * DS
    # v(s)^2 = min over s' >= s of v_curve(s')^2 + 2 b (s' - s): a reverse running minimum.
    reach = np.minimum.accumulate((v_curve ** 2 + 2 * b_comf * s)[::-1])[::-1]
    return np.sqrt(np.maximum(reach - 2 * b_comf * s, 0.0))


def _travel_time(limits: np.ndarray) -> np.ndarray:
    """Time ``(P,)`` to reach each path point from the path start at the speed limits."""
    return np.concatenate([[0.0], np.cumsum(DS / np.maximum(limits[:-1], 0.5))])


class _Signals:
    """Two signal groups alternating with an all-red clearance, from a cycle offset."""

    def __init__(self, greens: tuple[float, float], offset: float) -> None:
        self.greens = greens
        self.cycle = greens[0] + greens[1] + 2 * CLEARANCE
        self.offset = offset

    def start(self, group: int) -> float:
        return 0.0 if group == 0 else self.greens[0] + CLEARANCE

    def green(self, group: np.ndarray, t: float) -> np.ndarray:
        """Whether each signal ``group`` ``(N,)`` shows green at time ``t``; -1 is no signal."""
        phase = (t + self.offset) % self.cycle
        starts = np.where(group == 0, 0.0, self.greens[0] + CLEARANCE)
        lengths = np.where(group == 0, self.greens[0], self.greens[1])
        return (group < 0) | ((phase >= starts) & (phase < starts + lengths))


def _signals_for(rng: np.random.Generator, group: int, arrival: float) -> _Signals:
    """A cycle that is green for ``group`` around the focal's ``arrival`` time (s), or, one
    time in four, turns green just as it arrives so that it slows or waits."""
    greens = (float(rng.uniform(14.0, 28.0)), float(rng.uniform(12.0, 24.0)))
    sig = _Signals(greens, 0.0)
    if rng.random() < 0.75:
        phase = sig.start(group) + rng.uniform(3.0, greens[group] - 5.0)
    else:
        phase = sig.start(group) - rng.uniform(-0.5, 1.5)
    sig.offset = float((phase - arrival) % sig.cycle)
    return sig


def _focal_plan(net: RoadNetwork, rng: np.random.Generator) -> tuple[Plan, str]:
    """Where the focal starts (``s`` still to be timed) and which decision it will take."""
    if net.kind == "road":
        arm = net.arms[0]
        sides = [side for side in (INBOUND, OUTBOUND) if len(arm.lanes(side)) >= 2]
        side = int(rng.choice(sides))
        lanes = arm.lanes(side)
        slot = int(rng.integers(len(lanes)))
        options = [j for j in (slot - 1, slot + 1) if 0 <= j < len(lanes)]
        target = int(rng.choice(options))
        # Lower slot indices lie towards the centre line, i.e. to the driver's left.
        return Plan(0, side, slot, 0.0, change_to=target), (
            "lane_change_left" if target < slot else "lane_change_right")
    a = int(rng.integers(len(net.arms)))
    arm = net.arms[a]
    vehicle_lanes = arm.lanes(INBOUND, ("VEHICLE",)) or arm.lanes(INBOUND)
    slot = int(rng.choice([s.index for s in vehicle_lanes]))
    options = [c for c in net.connectors if c.arm_in == a and c.lane_type == "VEHICLE"]
    turns = sorted({c.turn for c in options}, key=TURN_CODES.get)
    # Left turns wait for gaps and miss the window more often: draw them more often.
    weights = np.array([1.2 if t == "left" else 1.0 for t in turns])
    turn = str(rng.choice(turns, p=weights / weights.sum()))
    choices = [c for c in options if c.turn == turn]
    conn = min(choices, key=lambda c: (abs(c.slot_in - slot), c.slot_in))
    plan = Plan(a, INBOUND, slot, arm.length - 1.0, connector=conn)
    if conn.slot_in != slot:
        end = float(arm.breaks[1] + rng.uniform(3.0, 15.0))
        span = abs(conn.slot_in - slot) * arm.speed_limit * rng.uniform(3.0, 4.5)
        plan.change_to, plan.change_at = conn.slot_in, (end + span, end)
    return plan, turn


def _time_focal(net: RoadNetwork, plan: Plan, driver: Driver, rng: np.random.Generator
                ) -> tuple[Plan, float]:
    """Move the focal's start so that it would reach its decision soon after the history of
    the earliest possible recorded window.

    Returns the plan and the nominal decision time (s since the simulation start).
    """
    # Aim early: leaders and red lights only ever delay it, and the window absorbs delays.
    arrival = (WARMUP + BENCHMARK_OBSERVED + 20) * DT
    arm = net.arms[plan.arm]
    if net.kind == "road":
        # Time a lane-keeping pass through the whole road, then put the change at ``arrival``.
        start = arm.length - 1.0 if plan.side == INBOUND else 1.0
        probe = build_path(net, Plan(0, plan.side, plan.slot, start))
        limits = speed_limits(probe.points, driver.v0, driver.a_lat, driver.b_comf)
        times = _travel_time(limits)
        # Be near the middle of the road when the lane change begins.
        mid = int(np.clip(len(times) // 2 + rng.integers(-40, 40), 0, len(times) - 1))
        first = int(np.searchsorted(times, times[mid] - arrival))
        at_change = int(np.searchsorted(times, times[first] + arrival))
        direction = -1.0 if plan.side == INBOUND else 1.0
        s0 = start + direction * first * DS
        c0 = start + direction * at_change * DS
        span = driver.v0 * rng.uniform(3.0, 5.0)
        plan.s, plan.change_at = float(s0), (float(c0), float(c0 + direction * span))
        return plan, arrival
    path = build_path(net, plan)
    limits = speed_limits(path.points, driver.v0, driver.a_lat, driver.b_comf)
    times = _travel_time(limits)
    at_junction = times[min(int(path.s_connector / DS), len(times) - 1)]
    first = int(np.searchsorted(times, at_junction - arrival))
    plan.s = float(max(plan.s - first * DS, arm.stop_s + 5.0))
    if plan.change_to is not None and plan.change_at[1] >= plan.s:
        # The start moved past the lane change: start in the target lane instead.
        plan.slot, plan.change_to = plan.change_to, None
    return plan, arrival


def _random_plan(net: RoadNetwork, rng: np.random.Generator, a: int, side: int, slot: int,
                 s: float, kinds: tuple[str, ...] = ("VEHICLE", "BUS"),
                 turns: tuple[str, ...] = TURNS, may_change: bool = True) -> Plan:
    """A plan from a spawn point: a random movement at the junction and, sometimes, a lane
    change to a neighbour while lane changes are allowed."""
    arm = net.arms[a]
    plan = Plan(a, side, slot, s)
    lanes = [x.index for x in arm.lanes(side, kinds)]
    neighbours = [j for j in (slot - 1, slot + 1) if j in lanes]
    solid = arm.breaks[1] if net.kind != "road" else 0.0
    room = (s - solid - 10.0) if side == INBOUND else (arm.length - s - 10.0)
    if may_change and neighbours and room > 40.0 and rng.random() < 0.12:
        span = arm.speed_limit * rng.uniform(3.0, 5.0)
        lead = rng.uniform(3.0, max(room - span, 4.0))
        direction = -1.0 if side == INBOUND else 1.0
        c0 = s + direction * lead
        plan.change_to = int(rng.choice(neighbours))
        plan.change_at = (float(c0), float(c0 + direction * span))
    if side == INBOUND and net.kind != "road":
        lane = plan.change_to if plan.change_to is not None else slot
        exits = [c for c in net.exits(a, lane, kinds) if c.turn in turns]
        if not exits:
            plan.change_to = None
            exits = net.exits(a, slot, kinds)
        if exits:
            plan.connector = exits[int(rng.integers(len(exits)))]
    return plan


def _spawn_points(net: RoadNetwork, rng: np.random.Generator, mean_gap: float,
                  kinds: tuple[str, ...], anchor: np.ndarray, reach: float
                  ) -> list[tuple[int, int, int, float]]:
    """(arm, side, slot, s) of vehicles spaced along every lane by a renewal process, those
    within ``reach`` of ``anchor``."""
    points = []
    for a, arm in enumerate(net.arms):
        for side in (INBOUND, OUTBOUND):
            lo = arm.stop_s + 1.0 if side == INBOUND else 2.0
            for slot in arm.lanes(side, kinds):
                # Enough draws to cover the arm even at the shortest spacings.
                gaps = 7.5 + rng.exponential(mean_gap, int(arm.length / 7.5) + 1)
                s = lo + rng.uniform(0.0, mean_gap) + np.concatenate([[0.0], np.cumsum(gaps)])
                s = s[s < arm.length - 5.0]
                near = np.linalg.norm(arm.at(s, slot.offset) - anchor, axis=1) <= reach
                points += [(a, side, slot.index, float(x)) for x in s[near]]
    return points


def _pedestrian_path(net: RoadNetwork, rng: np.random.Generator) -> np.ndarray:
    """A walk ``(K, 2)`` along a sidewalk, across a crosswalk where the arm has one."""
    arm = net.arms[int(rng.integers(len(net.arms)))]
    side = int(rng.choice([INBOUND, OUTBOUND]))
    junction = net.kind != "road"
    if arm.crosswalk is not None and rng.random() < 0.55:
        middle = sum(arm.crosswalk) / 2
        # At a junction people reach the zebra from along the arm and walk on along it.
        before, after = (1.0, 1.0) if junction else rng.choice([-1.0, 1.0], size=2)
        s0 = middle + before * rng.uniform(2.0, 30.0)
        s1 = middle + after * rng.uniform(10.0, 40.0)
        raw = np.concatenate([arm.at(np.linspace(s0, middle, 8), arm.sidewalk(side)),
                              arm.at(np.linspace(middle, s1, 8), arm.sidewalk(-side))])
    else:
        lo, hi = (2.0, 70.0) if junction else (120.0, 280.0)
        s0 = float(rng.uniform(lo, hi))
        s1 = float(np.clip(s0 + rng.uniform(-60.0, 60.0), 0.5, arm.length))
        raw = arm.at(np.linspace(s0, s1, 8), arm.sidewalk(side))
    raw = raw[np.r_[True, np.linalg.norm(np.diff(raw, axis=0), axis=1) > 1e-6]]
    return resample(chaikin(raw), DS)


def _pedestrians(net: RoadNetwork, rng: np.random.Generator, count: int,
                 standing_share: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """Positions ``(M, STEPS, 2)`` and headings ``(M, STEPS)`` of ``count`` pedestrians,
    ``standing_share`` of whom stand."""
    positions = np.zeros((count, STEPS, 2))
    heading = np.zeros((count, STEPS))
    t = np.arange(STEPS) * DT
    for m in range(count):
        path = _pedestrian_path(net, rng)
        if len(path) < 3:
            path = np.concatenate([path, path[-1:] + [[0.3, 0.0], [0.6, 0.0]]])
        standing = rng.random() < standing_share
        speed = 0.0 if standing else rng.uniform(0.9, 1.6)
        # Those who stand wait at the start of their walk, on the sidewalk.
        start = 0.0 if standing else rng.uniform(0.0, 0.5) * (len(path) - 1) * DS
        wobble = 1 + 0.08 * np.sin(2 * np.pi * t / rng.uniform(4.0, 9.0) + rng.uniform(0, 6.3))
        s = np.minimum(start + np.cumsum(speed * wobble * DT), (len(path) - 1) * DS)
        idx = np.minimum((s / DS).astype(int), len(path) - 2)
        frac = (s / DS - idx)[:, None]
        positions[m] = path[idx] * (1 - frac) + path[idx + 1] * frac
        d = path[idx + 1] - path[idx]
        heading[m] = np.arctan2(d[:, 1], d[:, 0])
    return positions, heading


@dataclass
class _Movers:
    """Stacked paths and parameters of N movers for the vectorised simulation."""

    points: np.ndarray  # (N, P, 2), padded with the last point
    tangents: np.ndarray  # (N, P, 2)
    limits: np.ndarray  # (N, P) speed limits
    ends: np.ndarray  # (N,) path lengths
    drivers: list[Driver]
    s_stop: np.ndarray  # (N,) arc length of the stop line (inf: none)
    group: np.ndarray  # (N,) signal group (-1: none)
    s_connector: np.ndarray  # (N,)
    s_exit: np.ndarray  # (N,)
    turn: np.ndarray  # (N,) TURN_CODES, 0 without a junction
    arm_in: np.ndarray  # (N,) approach arm, -1 without a junction
    v_start: np.ndarray  # (N,)
    changes: _Changes | None = None  # intent that changes during the run (None: none)


@dataclass
class _Changes:
    """What changes in each of N movers' minds while the simulation runs."""

    drift: np.ndarray  # (N, STEPS) desired-speed factor (ones: none)
    first_limits: np.ndarray  # (N, P) speed limits towards the first exit (a copy: none)
    decide_step: np.ndarray  # (N,) the latest step it heads for the first exit
    stop_step: np.ndarray  # (N,) when it brakes for an unseen cause (STEPS: never)
    stop_steps: np.ndarray  # (N,) for how many steps


def _changes(m: _Movers, plans: list[Plan], params: WorldParams, extra: np.random.Generator,
             net: RoadNetwork) -> _Changes:
    """Draw the intent changes ``params`` asks for (from the second stream)."""
    n, size = m.points.shape[:2]
    intent = params.intent
    drift = np.ones((n, STEPS))
    if intent.speed_drift > 0:
        drift = np.clip(1 + ou_process(extra, (n, STEPS), intent.speed_drift,
                                       intent.speed_drift_time), 0.6, 1.25)
    first_limits = m.limits.copy()
    decide_step = np.zeros(n, dtype=int)
    for i, plan in enumerate(plans):
        if plan.first_connector is None:
            continue
        first = build_path(net, Plan(plan.arm, plan.side, plan.slot, plan.s, plan.change_to,
                                     plan.change_at, plan.first_connector, plan.abort))
        d = m.drivers[i]
        limits = speed_limits(first.points, d.v0, d.a_lat, d.b_comf)[:size]
        first_limits[i, :len(limits)], first_limits[i, len(limits):] = limits, d.v0
        decide_step[i] = int(extra.integers(0, STEPS))
    stop_step = np.full(n, STEPS)
    stop_steps = np.zeros(n, dtype=int)
    stops = extra.random(n) < intent.stop_and_go if intent.stop_and_go > 0 else np.zeros(n, bool)
    stop_step[stops] = extra.integers(WARMUP, STEPS - 20, stops.sum())
    stop_steps[stops] = extra.integers(10, 51, stops.sum())
    return _Changes(drift, first_limits, decide_step, stop_step, stop_steps)


def _stack(net: RoadNetwork, plans: list[Plan], paths: list[Path], drivers: list[Driver],
           v_start: np.ndarray) -> _Movers:
    n = len(paths)
    size = max(len(p.points) for p in paths)
    points = np.zeros((n, size, 2))
    tangents = np.zeros((n, size, 2))
    limits = np.zeros((n, size))
    for i, (path, d) in enumerate(zip(paths, drivers, strict=True)):
        k = len(path.points)
        points[i, :k], points[i, k:] = path.points, path.points[-1]
        tangent = unit(headings(path.points))
        tangents[i, :k], tangents[i, k:] = tangent, tangent[-1]
        limits[i, :k] = speed_limits(path.points, d.v0, d.a_lat, d.b_comf)
        limits[i, k:] = d.v0
    s_stop = np.full(n, np.inf)
    group = np.full(n, -1)
    turn = np.zeros(n, dtype=int)
    arm_in = np.full(n, -1)
    for i, (plan, path) in enumerate(zip(plans, paths, strict=True)):
        if plan.connector is not None:
            arm = net.arms[plan.arm]
            s_stop[i] = path.s_connector - arm.stop_s
            group[i] = arm.group
            turn[i] = TURN_CODES[plan.connector.turn]
            arm_in[i] = plan.arm
    return _Movers(points, tangents, limits,
                   np.array([(len(p.points) - 1) * DS for p in paths]), drivers, s_stop, group,
                   np.array([p.s_connector for p in paths]), np.array([p.s_exit for p in paths]),
                   turn, arm_in, v_start)


def _sample(m: _Movers, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points and unit tangents at arc lengths ``s`` ``(N,)`` or ``(N, K)`` of each path."""
    f = s / DS
    idx = np.clip(f.astype(int), 0, m.points.shape[1] - 2)
    w = np.clip(f - idx, 0.0, 1.0)[..., None]
    rows = np.arange(len(s)).reshape((-1,) + (1,) * (s.ndim - 1))
    p = m.points[rows, idx] * (1 - w) + m.points[rows, idx + 1] * w
    t = m.tangents[rows, idx] * (1 - w) + m.tangents[rows, idx + 1] * w
    return p, t / np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-9)


def _leaders(m: _Movers, s: np.ndarray, pos: np.ndarray, tan: np.ndarray, active: np.ndarray,
             obstacles: np.ndarray, velocity: np.ndarray, half: np.ndarray,
             half_all: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gap ``(N,)`` to the nearest obstacle on each mover's path ahead and its speed along it.

    Obstacles ``(M, 2)`` are the N movers followed by pedestrians. Only pairs within reach and
    roughly ahead are tested against the lookahead samples, which keeps this sparse.
    """
    n = len(s)
    rows = np.arange(n)
    rx = obstacles[None, :, 0] - pos[:, None, 0]
    ry = obstacles[None, :, 1] - pos[:, None, 1]
    reach = LOOK_STEP * LOOK_COUNT + BLOCK_RADIUS
    near = (rx * tan[:, None, 0] + ry * tan[:, None, 1] > -BLOCK_RADIUS) & (
        rx * rx + ry * ry < reach * reach)
    near[rows, rows] = False
    near[:, :n] &= active[None, :]
    gap = np.full(len(obstacles), np.inf)[None, :].repeat(n, 0)
    ii, jj = np.nonzero(near)
    if len(ii):
        # Lookahead samples on the path grid itself (no interpolation): the projection below
        # recovers the exact distance along the path.
        stride = int(round(LOOK_STEP / DS))
        base = np.rint(s / DS).astype(int)
        idx = np.minimum(base[:, None] + stride * np.arange(1, LOOK_COUNT + 1)[None, :],
                         m.points.shape[1] - 1)
        look, look_tan = m.points[rows[:, None], idx], m.tangents[rows[:, None], idx]
        ahead = (idx - s[:, None] / DS) * DS  # (N, K)
        dx = obstacles[jj, 0][:, None] - look[ii, :, 0]
        dy = obstacles[jj, 1][:, None] - look[ii, :, 1]
        hit = dx * dx + dy * dy < BLOCK_RADIUS ** 2
        found = hit.any(axis=1)
        k = hit.argmax(axis=1)
        p = np.arange(len(ii))
        along = ahead[ii, k] + dx[p, k] * look_tan[ii, k, 0] + dy[p, k] * look_tan[ii, k, 1]
        gap[ii[found], jj[found]] = (along - half[ii] - half_all[jj])[found]
    # Two movers on each other's paths: the one further from the other yields.
    movers = gap[:, :n]
    mutual = np.isfinite(movers) & np.isfinite(movers.T)
    yields = (movers > movers.T) | ((movers == movers.T) & (rows[:, None] > rows[None, :]))
    gap[:, :n] = np.where(mutual & ~yields, np.inf, movers)
    leader = gap.argmin(axis=1)
    g = gap[rows, leader]
    speed = velocity[leader, 0] * tan[:, 0] + velocity[leader, 1] * tan[:, 1]
    return g, np.maximum(speed, 0.0)


def _window_start(decision_step: int, delay: int) -> int:
    """First simulated step of the recorded window that puts the focal's decision (at
    simulated ``decision_step``) ``delay`` steps after the observed history, where possible."""
    return int(np.clip(decision_step - BENCHMARK_OBSERVED - delay, WARMUP, STEPS - TOTAL_STEPS))


def _simulate(m: _Movers, signals: _Signals | None, opposite: np.ndarray,
              ped_pos: np.ndarray, ped_vel: np.ndarray, decision: float,
              delay: int) -> tuple[np.ndarray, np.ndarray]:
    """Arc lengths and speeds ``(N, STEPS)`` of the movers under IDM, from ``s = 0``.

    Leaders are searched every second step (a 0.2 s reaction time); in between the gap is
    carried forward with the last seen relative speed. The run stops once the window that
    puts the focal's ``decision`` (an arc length) ``delay`` steps into the future is complete;
    later steps stay zero.
    """
    n = len(m.ends)
    d = m.drivers
    headway = np.array([x.headway for x in d])
    jam = np.array([x.jam_gap for x in d])
    a_max = np.array([x.a_max for x in d])
    sqrt_ab = 2 * np.sqrt(a_max * np.array([x.b_comf for x in d]))
    half = np.array([x.length for x in d]) / 2
    half_all = np.concatenate([half, np.full(ped_pos.shape[0], 0.3)])
    left_turner = m.turn == TURN_CODES["left"]
    oncoming = (opposite[np.maximum(m.arm_in, 0)][:, None] == m.arm_in[None, :]) & (
        m.arm_in[:, None] >= 0) & (m.turn[None, :] == TURN_CODES["straight"])
    has_oncoming = left_turner & oncoming.any(axis=1)
    waited = np.zeros(n)  # seconds a left turner has waited: impatience shrinks the gap it needs
    s, v = np.zeros(n), m.v_start.astype(float).copy()
    changes = m.changes
    # Movers still heading for their first exit, and where each unseen cause stops one.
    undecided = np.zeros(n, bool) if changes is None else changes.decide_step > 0
    stop_at = np.full(n, np.inf)
    s_hist, v_hist = np.zeros((n, STEPS)), np.zeros((n, STEPS))
    gap, lead_speed = np.full(n, np.inf), v.copy()
    end = STEPS
    for step in range(STEPS):
        if step == end:
            break
        s_hist[:, step], v_hist[:, step] = s, v
        if end == STEPS and s[0] >= decision:
            end = _window_start(step, delay) + TOTAL_STEPS
        if step % 2 == 0:
            pos, tan = _sample(m, s)
            obstacles = np.concatenate([pos, ped_pos[:, step]])
            velocity = np.concatenate([v[:, None] * tan, ped_vel[:, step]])
            gap, lead_speed = _leaders(m, s, pos, tan, s < m.ends, obstacles, velocity, half,
                                       half_all)
        else:
            gap = gap - (v - lead_speed) * DT
        g, u = gap, np.where(np.isfinite(gap), lead_speed, v)
        if signals is not None:
            stopping = v * v / (2 * 4.5)
            to_line = m.s_stop - s - half
            red = ~signals.green(m.group, step * DT)
            stop = red & (to_line > np.maximum(stopping - 1.0, -0.5))
            virtual = np.where(stop, to_line, np.inf)
            if has_oncoming.any():
                # Left turners wait just inside the junction while oncoming traffic is close
                # or has not yet crossed their path (the first part of the junction).
                crossed = np.where(np.isfinite(m.s_connector),
                                   0.4 * m.s_connector + 0.6 * m.s_exit, np.inf)
                eta = np.where(s < m.s_connector, (m.s_connector - s) / np.maximum(v, 0.1),
                               np.where(s < crossed, 0.0, np.inf))
                needed = np.maximum(4.0 - 0.5 * waited, 1.0)
                busy = (oncoming & (eta[None, :] < needed[:, None])).any(axis=1)
                to_wait = m.s_connector + 3.0 + jam - s - half
                wait = has_oncoming & busy & (to_wait > np.maximum(stopping - 1.0, -0.5))
                waited += np.where(wait & (v < 1.0), DT, 0.0)
                virtual = np.minimum(virtual, np.where(wait, to_wait, np.inf))
            closer = virtual < g
            g = np.where(closer, virtual, g)
            u = np.where(closer, 0.0, u)
        limit = _limit_at(m.limits, s)
        if changes is not None:
            # Brake to a halt a comfortable distance ahead, wait, drive on.
            stop_at = np.where(changes.stop_step == step, s + half + v * v / 5.0 + 2.0, stop_at)
            halted = (step >= changes.stop_step) & (
                step < changes.stop_step + changes.stop_steps)
            to_stop = np.where(halted, stop_at - s - half, np.inf)
            closer = to_stop < g
            g, u = np.where(closer, to_stop, g), np.where(closer, 0.0, u)
            undecided &= (step < changes.decide_step) & (s < m.s_connector - 10.0)
            limit = np.where(undecided, _limit_at(changes.first_limits, s), limit)
            limit = limit * changes.drift[:, step]
        desired = np.maximum(limit, 0.3)
        s_star = jam + np.maximum(v * headway + v * (v - u) / sqrt_ab, 0.0)
        interaction = np.where(np.isfinite(g), (s_star / np.maximum(g, 0.2)) ** 2, 0.0)
        accel = np.clip(a_max * (1 - (v / desired) ** 4 - interaction), -7.0, a_max)
        v_new = np.maximum(v + accel * DT, 0.0)
        s = s + (v + v_new) / 2 * DT
        v = v_new
    return s_hist, v_hist


def _limit_at(limits: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Each mover's entry of ``limits`` ``(N, P)`` at its arc length ``s`` ``(N,)``."""
    idx = np.clip((s / DS).astype(int), 0, limits.shape[1] - 1)
    return limits[np.arange(len(s)), idx]


def _mover_kind(rng: np.random.Generator, lane_type: str) -> str:
    if lane_type == "BUS" and rng.random() < 0.5:
        return "bus"
    return str(rng.choice(["vehicle", "motorcyclist", "bus"], p=[0.94, 0.03, 0.03]))


def _parked(net: RoadNetwork, rng: np.random.Generator, limit: int, reach: float = 120.0
            ) -> list[tuple[np.ndarray, float]]:
    """Positions and headings of cars parked along the kerbs, ``reach`` metres of each."""
    spots = []
    for arm in net.arms:
        for side, offset in arm.parking.items():
            lo = arm.stop_s + 8.0 if net.kind != "road" else 100.0
            s = lo + rng.exponential(25.0)
            while s < lo + reach:
                point, heading = arm.frame(np.array([s]))
                spots.append((point[0] + offset * unit(heading[0] + np.pi / 2),
                              float(heading[0] + (np.pi if side == INBOUND else 0.0))))
                s += 6.5 + rng.exponential(18.0)
    order = rng.permutation(len(spots))[:limit]
    return [spots[i] for i in sorted(order)]


def _statics(net: RoadNetwork, rng: np.random.Generator, count: int
             ) -> list[tuple[str, np.ndarray, float]]:
    """Static objects beside the road: cones, signs, parked bicycles, clutter."""
    kinds = ["static", "static", "construction", "riderless_bicycle", "background", "unknown"]
    objects = []
    for _ in range(count):
        arm = net.arms[int(rng.integers(len(net.arms)))]
        side = int(rng.choice([INBOUND, OUTBOUND]))
        lo, hi = (2.0, 90.0) if net.kind != "road" else (100.0, 300.0)
        s = np.array([rng.uniform(lo, hi)])
        offset = arm.sidewalk(side) + rng.uniform(-1.2, 1.5) * side
        objects.append((str(rng.choice(kinds)), arm.at(s, offset)[0],
                        float(rng.uniform(-np.pi, np.pi))))
    return objects


def _companion_plan(net: RoadNetwork, rng: np.random.Generator, focal: Plan,
                    driver: Driver) -> Plan:
    """A vehicle following the focal in its lane or the next: AV2's focal tracks are near the
    AV, and this one is usually the closest candidate for it."""
    arm = net.arms[focal.arm]
    direction = 1.0 if focal.side == INBOUND else -1.0  # "behind" in arm coordinates
    lanes = [x.index for x in arm.lanes(focal.side)]
    slot = int(rng.choice([j for j in (focal.slot - 1, focal.slot, focal.slot + 1) if j in lanes]))
    s = float(np.clip(focal.s + direction * (rng.uniform(8.0, 30.0) + driver.length),
                      arm.stop_s + 2.0, arm.length - 1.0))
    if net.kind == "road":
        return Plan(focal.arm, focal.side, slot, s)
    return _random_plan(net, rng, focal.arm, focal.side, slot, s)


def _pick_av(positions: np.ndarray, present: np.ndarray, kinds: list[str],
             rng: np.random.Generator) -> int:
    """The AV among the movers ``(N, T, 2)``: one of the three vehicles that stay closest to the
    focal (mover 0) over the whole window. Raises PlanError when none stays within 40 m."""
    distance = np.linalg.norm(positions - positions[:1], axis=-1).mean(axis=1)
    usable = present.all(axis=1) & np.array([k == "vehicle" for k in kinds]) & (distance < 40.0)
    usable[0] = False
    candidates = np.flatnonzero(usable)
    if not len(candidates):
        raise PlanError("no vehicle stays near the focal to carry the sensors")
    closest = candidates[np.argsort(distance[candidates])[:3]]
    return int(rng.choice(closest))


def _decision_span(path: Path, net: RoadNetwork) -> tuple[float, float]:
    """Arc lengths where the focal's decision shows (a quarter of the way through its lane
    change or junction lane: past a left turner's waiting point) and where it ends."""
    start, end = path.s_change if net.kind == "road" else (path.s_connector, path.s_exit)
    return start + 0.25 * (end - start), end


def _check_window(path: Path, s: np.ndarray, net: RoadNetwork, delay: int) -> int:
    """The recorded window's first simulated step, after checking that the focal's decision
    starts in the future and is well under way by the last step (else PlanError)."""
    begin, end = _decision_span(path, net)
    crossed = np.nonzero(s >= begin)[0]
    if not len(crossed):
        raise PlanError("the focal never reaches its decision")
    start = _window_start(int(crossed[0]), delay)
    actual = crossed[0] - BENCHMARK_OBSERVED - start
    recorded = s[start:start + TOTAL_STEPS]
    if not DECISION_DELAY[0] <= actual <= TOTAL_STEPS - BENCHMARK_OBSERVED - 15:
        raise PlanError(f"the focal decision starts {actual} steps into the future")
    if recorded[-1] < begin + 0.25 * (end - begin):
        raise PlanError("the focal decision is not far enough along by the last step")
    if recorded[BENCHMARK_OBSERVED - 1] - recorded[0] < 5.0:
        raise PlanError("the focal barely moves in its history")
    return start


def _spawn_movers(net: RoadNetwork, rng: np.random.Generator, plans: list[Plan],
                  drivers: list[Driver], anchor: np.ndarray, reach: float,
                  params: WorldParams) -> None:
    """Add vehicles (within ``reach`` of ``anchor``) and cyclists to ``plans``/``drivers``.

    The focal's lanes stay clear ahead of it (only just ahead of it, one time in six), so
    that its planned timing mostly holds."""
    focal = plans[0]
    clear_ahead = 35.0 if rng.random() < 0.15 else np.inf
    mean_gap = float(rng.uniform(*params.density.mean_gap))
    for a, side, slot, s in _spawn_points(net, rng, mean_gap, ("VEHICLE", "BUS"), anchor,
                                          reach):
        arm = net.arms[a]
        ahead = (focal.s - s) * (1 if side == INBOUND else -1)
        if (focal.arm == a and focal.side == side and slot in (focal.slot, focal.change_to)
                and -12.0 < ahead < clear_ahead):
            continue
        if any(p.arm == a and p.side == side and p.slot == slot and abs(p.s - s) < 9.0
               for p in plans):
            continue
        plans.append(_random_plan(net, rng, a, side, slot, s))
        drivers.append(_driver(rng, _mover_kind(rng, arm.slot(side, slot).lane_type),
                               arm.speed_limit))
        if len(plans) >= params.density.movers:
            break
    bike_lanes = [(a, slot) for a, arm in enumerate(net.arms) for slot in arm.slots
                  if slot.lane_type == "BIKE"]
    n_cyclists = int(rng.choice([0, 1, 2, 3], p=[0.3, 0.35, 0.2, 0.15])) if bike_lanes else 0
    for _ in range(n_cyclists):
        a, slot = bike_lanes[int(rng.integers(len(bike_lanes)))]
        arm = net.arms[a]
        if net.kind == "road":
            s = float(np.clip(focal.s + rng.uniform(-60.0, 60.0), 5.0, arm.length - 10.0))
        else:
            s = float(rng.uniform(arm.stop_s + 5.0, min(arm.length - 10.0, reach)))
        if any(p.arm == a and p.side == slot.side and p.slot == slot.index and abs(p.s - s) < 10.0
               for p in plans):
            continue
        plans.append(_random_plan(net, rng, a, slot.side, slot.index, s, ("BIKE",),
                                  ("straight", "right"), may_change=False))
        drivers.append(_driver(rng, "cyclist", arm.speed_limit))


def _second_thoughts(net: RoadNetwork, plans: list[Plan], params: WorldParams,
                     extra: np.random.Generator) -> None:
    """Give the other movers' lane changes their aborts and every junction mover its first
    exit, as ``params`` asks (drawn from the second stream)."""
    intent = params.intent
    for plan in plans[1:] if intent.abort_lane_change > 0 else ():
        if plan.change_to is None or extra.random() >= intent.abort_lane_change:
            continue
        if plan.connector is not None:
            # Turned back, it leaves the junction from its own lane, the same way if it can.
            exits = net.exits(plan.arm, plan.slot, (plan.connector.lane_type,))
            same = [c for c in exits if c.turn == plan.connector.turn] or exits
            if not same:
                continue
            plan.connector = same[0]
        plan.abort = float(extra.uniform(0.3, 0.7))
    for plan in plans if intent.late_decision > 0 else ():
        if plan.connector is None or extra.random() >= intent.late_decision:
            continue
        lane = plan.change_to if plan.change_to is not None and plan.abort is None else plan.slot
        others = [c for c in net.exits(plan.arm, lane, (plan.connector.lane_type,))
                  if c.turn != plan.connector.turn]
        if others:
            plan.first_connector = others[int(extra.integers(len(others)))]


def _wander(movers: _Movers, s: np.ndarray, kinds: list[str], params: WorldParams,
            extra: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Lateral offsets ``(N, T)`` of each vehicle from its path at its arc lengths ``s``
    ``(N, T)``, and their rate per metre travelled: a process in distance, so a car that
    stands does not drift."""
    n, size = movers.points.shape[:2]
    obs = params.observation
    grid = smooth_process(extra, (n, size), obs.wander, obs.wander_length, step=DS)
    grid[[k not in ("vehicle", "bus", "motorcyclist") for k in kinds]] = 0.0
    f = np.clip(s / DS, 0, size - 1.001)
    idx = f.astype(int)
    w = (f - idx)
    rows = np.arange(n)[:, None]
    offset = grid[rows, idx] * (1 - w) + grid[rows, idx + 1] * w
    slope = (grid[rows, idx + 1] - grid[rows, idx]) / DS
    return offset, slope


def intent_events(plans: list[Plan], paths: list[Path], movers: _Movers, s_hist: np.ndarray,
                  start: int) -> dict[int, dict[str, list[int]]]:
    """When each mover's intent changed, in recorded steps (negative or past the window when
    it happened outside it): ``abort`` the steps it spent on its turned-back lane change,
    ``late_decision`` the step it settled on its own exit, ``stop`` the steps of its halt."""
    events: dict[int, dict[str, list[int]]] = {}
    changes = movers.changes
    for i, (plan, path) in enumerate(zip(plans, paths, strict=True)):
        mine = {}
        if plan.abort is not None:
            inside = np.flatnonzero((s_hist[i] >= path.s_change[0]) &
                                    (s_hist[i] <= path.s_change[1]))
            if len(inside):
                mine["abort"] = [int(inside[0]) - start, int(inside[-1]) - start]
        if plan.first_connector is not None and changes is not None:
            near = np.flatnonzero(s_hist[i] >= path.s_connector - 10.0)
            settled = min(int(changes.decide_step[i]), int(near[0]) if len(near) else STEPS)
            mine["late_decision"] = [settled - start]
        if changes is not None and changes.stop_step[i] < STEPS:
            first = int(changes.stop_step[i])
            mine["stop"] = [first - start, first + int(changes.stop_steps[i]) - start]
        if mine:
            events[i] = mine
    return events


def simulate(net: RoadNetwork, rng: np.random.Generator,
             params: WorldParams = DEFAULT_WORLD, extra: np.random.Generator | None = None
             ) -> World:
    """Sample traffic on ``net`` and simulate it; raises PlanError for an unusable draw.

    Agent 0 of the result is the focal vehicle; the AV is picked afterwards among the vehicles
    that stay near it. ``extra`` (required unless ``params`` is the default) draws whatever
    the default world does not have.
    """
    if extra is None and not params.is_default:
        raise ValueError("a world with non-default parameters needs its second stream")
    sensor_range = float(rng.uniform(*params.density.sensor_range))
    focal_plan, manoeuvre = _focal_plan(net, rng)
    limit = net.arms[focal_plan.arm].speed_limit
    focal_driver = _driver(rng, "vehicle", limit)
    focal_driver.v0 = limit * rng.uniform(0.85, 1.0)
    focal_plan, arrival = _time_focal(net, focal_plan, focal_driver, rng)
    companion = _driver(rng, "vehicle", limit)
    plans = [focal_plan, _companion_plan(net, rng, focal_plan, companion)]
    drivers = [focal_driver, companion]
    if net.kind == "road":
        anchor = net.arms[0].at(np.array([focal_plan.change_at[0]]), 0.0)[0]
    else:
        anchor = net.center
    _spawn_movers(net, rng, plans, drivers, anchor, sensor_range + 30.0, params)
    if extra is not None:
        _second_thoughts(net, plans, params, extra)
    paths = [build_path(net, p) for p in plans]
    v_start = np.array([d.v0 * (1.0 if i == 0 else rng.uniform(0.5, 1.0))
                        for i, d in enumerate(drivers)])
    movers = _stack(net, plans, paths, drivers, v_start)
    intent = params.intent
    if any(p.first_connector for p in plans) or intent.speed_drift > 0 or intent.stop_and_go > 0:
        movers.changes = _changes(movers, plans, params, extra, net)
    # Start below each mover's speed limit at its spawn point (curves, the focal's timing).
    v_start[:] = np.minimum(v_start, _limit_at(movers.limits, np.zeros(len(plans))))
    signals = None
    if net.kind != "road":
        signals = _signals_for(rng, net.arms[focal_plan.arm].group, arrival)
        red = ~signals.green(movers.group, 0.0)
        v_start[:] = np.where(red, np.minimum(v_start, np.sqrt(
            np.maximum(movers.s_stop - 5.0, 0.0) * 2 * 2.0)), v_start)

    fewest, most = params.density.pedestrians
    n_peds = int(rng.integers(fewest, most + 1))
    ped_pos, ped_head = _pedestrians(net, rng, n_peds, params.density.standing)
    ped_vel = np.gradient(ped_pos, DT, axis=1)
    opposite = np.array([-2 if o is None else o for o in net.opposite])
    delay = int(rng.integers(DECISION_DELAY[0], DECISION_DELAY[1] + 1))
    s_hist, v_hist = _simulate(movers, signals, opposite, ped_pos, ped_vel,
                               _decision_span(paths[0], net)[0], delay)
    start = _check_window(paths[0], s_hist[0], net, delay)
    # _check_window made sure the focal crosses the start of its decision.
    decision_step = int(np.argmax(s_hist[0] >= _decision_span(paths[0], net)[0])) - start
    recorded = slice(start, start + TOTAL_STEPS)
    s_rec, v_rec = s_hist[:, recorded], v_hist[:, recorded]
    pos, tan = _sample(movers, s_rec)
    present = s_rec < movers.ends[:, None] - 0.5
    kinds = [d.kind for d in drivers]
    heading = np.arctan2(tan[..., 1], tan[..., 0])
    velocity = v_rec[..., None] * tan
    if params.observation.wander > 0:
        offset, slope = _wander(movers, s_rec, kinds, params, extra)
        normal = np.stack([-tan[..., 1], tan[..., 0]], axis=-1)
        pos = pos + offset[..., None] * normal
        heading = heading + np.arctan(slope)
        velocity = velocity + (v_rec * slope)[..., None] * normal
    av = _pick_av(pos, present, kinds, rng)

    density = params.density
    parked = _parked(net, rng, int(rng.integers(0, density.parked + 1)), density.parking_reach)
    still = [("vehicle", p, h) for p, h in parked]
    still += _statics(net, rng, int(rng.integers(0, density.statics + 1)))
    positions = [pos, ped_pos[:, recorded]]
    headings_ = [heading, ped_head[:, recorded]]
    velocities = [velocity, ped_vel[:, recorded]]
    kinds += ["pedestrian"] * n_peds + [k for k, _, _ in still]
    moving = np.concatenate([v_rec.max(axis=1) > 0.5,
                             np.linalg.norm(ped_vel[:, recorded], axis=-1).max(axis=1) > 0.2,
                             np.zeros(len(still), dtype=bool)])
    if still:
        positions.append(np.repeat(np.stack([p for _, p, _ in still])[:, None], TOTAL_STEPS, 1))
        headings_.append(np.repeat(np.array([[h] for _, _, h in still]), TOTAL_STEPS, 1))
        velocities.append(np.zeros((len(still), TOTAL_STEPS, 2)))
    present = np.concatenate([present, np.ones((n_peds + len(still), TOTAL_STEPS), dtype=bool)])
    return World(np.concatenate(positions), np.concatenate(headings_),
                 np.concatenate(velocities), present, kinds, moving, 0, av, manoeuvre,
                 sensor_range, decision_step,
                 intent_events(plans, paths, movers, s_hist, start))

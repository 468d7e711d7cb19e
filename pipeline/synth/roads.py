"""Procedural road networks and their AV2-style lane graph.

A network is a 3- or 4-way signalised intersection or a plain multi-lane road. Each road leaving
the junction is an :class:`Arm`: a circular-arc reference curve with lanes at fixed lateral
offsets, so any point of a lane, a lane change or a sidewalk is ``arm.at(s, offset)``. The arms
are cut into pieces of 15-55 m (AV2's lane segments are about 20 m long); every piece of every
lane becomes one :class:`LaneSegment`, and Bezier connectors join the lanes across the junction.
Traffic in this city drives on the right, as in the AV2 cities.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull

from pipeline.synth.geometry import arc, bezier_turn, headings, resample, resample_count, unit, wrap

#: Dense sampling of lane centrelines, the resolution of every simulated path (m).
DENSE_SPACING = 0.5
#: Sidewalk centre beyond the drivable edge (m).
SIDEWALK_OFFSET = 2.0
#: Width of a parking strip along the kerb (m).
PARKING_WIDTH = 2.4

INBOUND, OUTBOUND = 1, -1
TURNS = ("left", "straight", "right")


@dataclass(frozen=True)
class Slot:
    """One lane across an arm: ``side`` INBOUND (towards the junction) or OUTBOUND, ``index``
    0 next to the centre line, ``offset`` the signed lateral offset of its centre (positive to
    the left of the arm's outward direction)."""

    side: int
    index: int
    offset: float
    width: float
    lane_type: str


@dataclass
class Arm:
    """A road leaving the junction at ``origin`` along ``heading``, bending at ``curvature``."""

    origin: np.ndarray
    heading: float
    curvature: float
    length: float
    slots: list[Slot]
    edge_in: float  # drivable edge on the inbound side (> 0)
    edge_out: float  # drivable edge on the outbound side (< 0)
    parking: dict[int, float]  # side -> lateral offset of its parking strip centre
    crosswalk: tuple[float, float] | None  # s-range of the zebra
    stop_s: float  # inbound vehicles stop here on red
    breaks: np.ndarray  # piece boundaries in s, from 0 to length
    speed_limit: float
    group: int  # signal group, -1 without a signal
    lane_ids: dict[tuple[int, int], list[int]] = field(default_factory=dict)

    def frame(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Reference points ``(K, 2)`` and outward headings ``(K,)`` at arc lengths ``s``."""
        return arc(self.origin, self.heading, self.curvature, np.asarray(s, dtype=float))

    def at(self, s: np.ndarray, offset: np.ndarray | float) -> np.ndarray:
        """Points ``(K, 2)`` at arc lengths ``s`` and lateral ``offset`` (scalar or ``(K,)``)."""
        points, heading = self.frame(s)
        return points + np.asarray(offset, dtype=float)[..., None] * unit(heading + np.pi / 2)

    def lanes(self, side: int, kinds: tuple[str, ...] = ("VEHICLE", "BUS")) -> list[Slot]:
        """This side's slots of the given lane types, from the centre line outwards."""
        return [s for s in self.slots if s.side == side and s.lane_type in kinds]

    def slot(self, side: int, index: int) -> Slot:
        """The slot at ``index`` on ``side``."""
        return next(s for s in self.slots if s.side == side and s.index == index)

    def sidewalk(self, side: int) -> float:
        """Lateral offset of the sidewalk on ``side``."""
        if side == INBOUND:
            return self.edge_in + SIDEWALK_OFFSET
        return self.edge_out - SIDEWALK_OFFSET


@dataclass
class LaneSegment:
    """One AV2 lane segment; ``center`` is the dense ``(P, 2)`` centreline in travel order."""

    id: int
    center: np.ndarray
    width: float
    lane_type: str
    left_boundary: np.ndarray
    right_boundary: np.ndarray
    left_mark: str
    right_mark: str
    is_intersection: bool
    predecessors: list[int] = field(default_factory=list)
    successors: list[int] = field(default_factory=list)
    left_neighbor: int | None = None
    right_neighbor: int | None = None


@dataclass(frozen=True)
class Connector:
    """A lane through the junction from inbound lane ``slot_in`` of ``arm_in`` to outbound lane
    ``slot_out`` of ``arm_out``."""

    arm_in: int
    slot_in: int
    arm_out: int
    slot_out: int
    turn: str
    lane_id: int
    lane_type: str


@dataclass
class RoadNetwork:
    """Arms, lane graph, crossings and drivable area of one scenario's world."""

    kind: str  # "cross", "tee" or "road"
    center: np.ndarray
    arms: list[Arm]
    lanes: dict[int, LaneSegment]
    connectors: list[Connector]
    crosswalks: list[tuple[int, np.ndarray, np.ndarray]]  # id, edge1 (2, 2), edge2 (2, 2)
    drivable: list[tuple[int, np.ndarray]]  # id, polygon (V, 2)
    opposite: list[int | None]  # the arm straight across, per arm
    ground: tuple[float, float, float]  # z = z0 + gx (x - cx) + gy (y - cy)

    def z(self, points: np.ndarray) -> np.ndarray:
        """Ground height ``(K,)`` under ``points`` ``(K, 2)``."""
        z0, gx, gy = self.ground
        return z0 + gx * (points[:, 0] - self.center[0]) + gy * (points[:, 1] - self.center[1])

    def exits(self, arm: int, slot: int, kinds: tuple[str, ...] = ("VEHICLE", "BUS")
              ) -> list[Connector]:
        """Connectors leaving inbound lane ``slot`` of ``arm``."""
        return [c for c in self.connectors
                if c.arm_in == arm and c.slot_in == slot and c.lane_type in kinds]


class _Ids:
    """Sequential map-element ids from a random base, as AV2's ids are large integers."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.next = int(rng.integers(10_000_000, 400_000_000))

    def __call__(self) -> int:
        self.next += 1
        return self.next


@dataclass(frozen=True)
class _Axis:
    """Cross-section shared by the two arms of one through road."""

    lanes_forward: int
    lanes_backward: int
    width: float
    bike: bool
    bus: bool
    parking: tuple[bool, bool]
    median: float
    center_mark: str
    speed_limit: float


def _sample_axis(rng: np.random.Generator, max_lanes: int = 3) -> _Axis:
    counts = [1, 2, 3][:max_lanes]
    probs = np.array([0.4, 0.4, 0.2][:max_lanes])
    forward, backward = rng.choice(counts, size=2, p=probs / probs.sum())
    if rng.random() < 0.6:  # most roads are symmetric
        backward = forward
    wide = forward + backward >= 3
    marks = ["DOUBLE_SOLID_YELLOW"] if wide else ["DOUBLE_SOLID_YELLOW", "DASHED_YELLOW",
                                                   "SOLID_YELLOW"]
    return _Axis(int(forward), int(backward), float(rng.uniform(3.1, 3.8)),
                 bool(rng.random() < 0.3), bool(wide and rng.random() < 0.25),
                 (bool(rng.random() < 0.5), bool(rng.random() < 0.5)),
                 float(rng.choice([0.3, 0.3, 2.0])) if wide else 0.3,
                 str(rng.choice(marks)), float(rng.uniform(9.5, 15.0)))


def _slots(axis: _Axis, n_in: int, n_out: int, park_in: bool, park_out: bool,
           rng: np.random.Generator) -> tuple[list[Slot], float, float, dict[int, float]]:
    """Lane slots, drivable edges and parking-strip offsets of one arm."""
    slots: list[Slot] = []
    edges: dict[int, float] = {}
    parking: dict[int, float] = {}
    bike_width = float(rng.uniform(1.5, 2.0))
    for side, count, park in ((INBOUND, n_in, park_in), (OUTBOUND, n_out, park_out)):
        edge = axis.median / 2
        for j in range(count):
            bus = axis.bus and j == count - 1 and count >= 2
            slots.append(Slot(side, j, side * (edge + axis.width / 2), axis.width,
                              "BUS" if bus else "VEHICLE"))
            edge += axis.width
        if axis.bike:
            slots.append(Slot(side, count, side * (edge + bike_width / 2), bike_width, "BIKE"))
            edge += bike_width
        if park:
            parking[side] = side * (edge + PARKING_WIDTH / 2)
            edge += PARKING_WIDTH
        edges[side] = side * edge
    return slots, edges[INBOUND], edges[OUTBOUND], parking


def _breaks(rng: np.random.Generator, first: float, length: float) -> np.ndarray:
    """Piece boundaries: a short first piece (the solid-line zone), then 20-55 m pieces."""
    cuts = [0.0, first]
    while cuts[-1] < length:
        cuts.append(cuts[-1] + float(rng.uniform(20.0, 55.0)))
    cuts[-1] = length
    if cuts[-1] - cuts[-2] < 10.0:
        del cuts[-2]
    return np.array(cuts)


def _boundary_count(arm: Arm, s0: float, s1: float) -> int:
    # Straight boundaries need only their ends; curved ones a vertex every ~3 degrees.
    return 2 + int(abs(arm.curvature) * (s1 - s0) / 0.05)


def _marks(arm: Arm, slot: Slot, piece: int, axis: _Axis, near_junction: bool) -> tuple[str, str]:
    """Left and right paint of ``slot``: yellow centre, white dividers (solid before the
    junction, where lane changes are not allowed), solid white at the kerb."""
    same_side = [s for s in arm.slots if s.side == slot.side]
    divider = "SOLID_WHITE" if near_junction and piece == 0 else "DASHED_WHITE"
    left = axis.center_mark if slot.index == 0 else divider
    if slot.lane_type == "BIKE":
        left = "SOLID_WHITE"
    if slot.index == len(same_side) - 1:
        right = "NONE" if slot.lane_type == "BIKE" else "SOLID_WHITE"
    else:
        right = "SOLID_WHITE" if same_side[slot.index + 1].lane_type == "BIKE" else divider
    return left, right


def _arm_lanes(arm: Arm, axis: _Axis, ids: _Ids, lanes: dict[int, LaneSegment],
               near_junction: bool) -> None:
    """Lane segments of every slot and piece of ``arm``, chained along and across."""
    frames = []  # per piece: dense and boundary reference points with their left normals
    for s0, s1 in zip(arm.breaks[:-1], arm.breaks[1:], strict=True):
        count = max(2, int(np.ceil((s1 - s0) / DENSE_SPACING)) + 1)
        dense, dense_heading = arm.frame(np.linspace(s0, s1, count))
        coarse, coarse_heading = arm.frame(np.linspace(s0, s1, _boundary_count(arm, s0, s1)))
        frames.append((dense, unit(dense_heading + np.pi / 2), coarse,
                       unit(coarse_heading + np.pi / 2)))
    for slot in arm.slots:
        chain = []
        for piece, (dense, dense_normal, coarse, coarse_normal) in enumerate(frames):
            left = coarse + (slot.offset - slot.side * slot.width / 2) * coarse_normal
            right = coarse + (slot.offset + slot.side * slot.width / 2) * coarse_normal
            center = dense + slot.offset * dense_normal
            if slot.side == INBOUND:  # inbound lanes run towards s = 0
                center, left, right = center[::-1], left[::-1], right[::-1]
            left_mark, right_mark = _marks(arm, slot, piece, axis, near_junction)
            lane = LaneSegment(ids(), center, slot.width, slot.lane_type, left, right,
                               left_mark, right_mark, False)
            lanes[lane.id] = lane
            chain.append(lane.id)
        arm.lane_ids[(slot.side, slot.index)] = chain
        # Inbound traffic flows from the far piece towards the junction.
        flow = chain if slot.side == OUTBOUND else chain[::-1]
        for a, b in zip(flow[:-1], flow[1:], strict=True):
            lanes[a].successors.append(b)
            lanes[b].predecessors.append(a)
    for slot in arm.slots:
        nxt = [s for s in arm.slots if s.side == slot.side and s.index == slot.index + 1]
        if not nxt:
            continue
        for a, b in zip(arm.lane_ids[(slot.side, slot.index)],
                        arm.lane_ids[(slot.side, nxt[0].index)], strict=True):
            lanes[a].right_neighbor = b
            lanes[b].left_neighbor = a


def _turn(arm_in: Arm, arm_out: Arm) -> str:
    delta = float(wrap(arm_out.heading - (arm_in.heading + np.pi)))
    return "left" if delta > np.pi / 4 else "right" if delta < -np.pi / 4 else "straight"


def _connect(network: RoadNetwork, ids: _Ids, a: int, slot_in: Slot, b: int, slot_out: Slot,
             turn: str, lane_type: str) -> None:
    """Add one junction lane from the end of ``slot_in`` on arm ``a`` to ``slot_out`` on ``b``."""
    arm_in, arm_out = network.arms[a], network.arms[b]
    p0 = arm_in.at(np.array([0.0]), slot_in.offset)[0]
    p1 = arm_out.at(np.array([0.0]), slot_out.offset)[0]
    raw = bezier_turn(p0, arm_in.heading + np.pi, p1, arm_out.heading)
    center = resample(raw, DENSE_SPACING)
    normal = unit(headings(center) + np.pi / 2)
    width = min(slot_in.width, slot_out.width)
    n_bound = 2 + int(abs(float(wrap(arm_out.heading - arm_in.heading - np.pi))) / 0.08)
    left = resample_count(center + width / 2 * normal, n_bound)
    right = resample_count(center - width / 2 * normal, n_bound)
    lane = LaneSegment(ids(), center, width, lane_type, left, right, "NONE", "NONE", True)
    before = arm_in.lane_ids[(INBOUND, slot_in.index)][0]
    after = arm_out.lane_ids[(OUTBOUND, slot_out.index)][0]
    lane.predecessors.append(before)
    lane.successors.append(after)
    network.lanes[before].successors.append(lane.id)
    network.lanes[after].predecessors.append(lane.id)
    network.lanes[lane.id] = lane
    network.connectors.append(Connector(a, slot_in.index, b, slot_out.index, turn, lane.id,
                                        lane_type))


def _junction_lanes(network: RoadNetwork, ids: _Ids) -> None:
    """Connectors of every approach: left from the leftmost lane, right from the rightmost,
    straight lane by lane; lanes left without a movement become extra turn lanes."""
    for a, arm_in in enumerate(network.arms):
        ins = arm_in.lanes(INBOUND)
        targets = {_turn(arm_in, arm_out): b for b, arm_out in enumerate(network.arms) if b != a}
        moves: dict[int, list[tuple[str, int, int]]] = {s.index: [] for s in ins}
        for turn, b in targets.items():
            outs = network.arms[b].lanes(OUTBOUND)
            if turn == "left":
                moves[ins[0].index].append((turn, b, outs[0].index))
            elif turn == "right":
                moves[ins[-1].index].append((turn, b, outs[-1].index))
            else:
                for j in range(min(len(ins), len(outs))):
                    moves[ins[j].index].append((turn, b, outs[j].index))
        for j, lane_moves in moves.items():
            if lane_moves:
                continue
            turn = "left" if "left" in targets and j < len(ins) / 2 else "right"
            if turn not in targets:
                turn = "left"
            outs = network.arms[targets[turn]].lanes(OUTBOUND)
            k = min(j, len(outs) - 1) if turn == "left" else max(len(outs) - len(ins) + j, 0)
            lane_moves.append((turn, targets[turn], outs[k].index))
        for j, lane_moves in moves.items():
            for turn, b, k in lane_moves:
                _connect(network, ids, a, ins[j], b, network.arms[b].slot(OUTBOUND, k), turn,
                         "VEHICLE")
        bikes = arm_in.lanes(INBOUND, ("BIKE",))
        for turn in ("straight", "right"):
            if not bikes or turn not in targets:
                continue
            b = targets[turn]
            outs = network.arms[b].lanes(OUTBOUND, ("BIKE",)) or network.arms[b].lanes(OUTBOUND)
            _connect(network, ids, a, bikes[0], b, outs[-1], turn, "BIKE")


def _piece_polygons(arm: Arm, ids: _Ids) -> list[tuple[int, np.ndarray]]:
    """Drivable area of each piece of ``arm``: the full width between its kerbs."""
    polygons = []
    for s0, s1 in zip(arm.breaks[:-1], arm.breaks[1:], strict=True):
        s = np.linspace(s0, s1, _boundary_count(arm, s0, s1))
        ring = np.concatenate([arm.at(s, arm.edge_in), arm.at(s[::-1], arm.edge_out)])
        polygons.append((ids(), ring))
    return polygons


def _crosswalk(arm: Arm, ids: _Ids) -> tuple[int, np.ndarray, np.ndarray]:
    s0, s1 = arm.crosswalk
    span = np.array([arm.edge_out, arm.edge_in])
    return (ids(), arm.at(np.full(2, s0), span), arm.at(np.full(2, s1), span))


def _ground(rng: np.random.Generator) -> tuple[float, float, float]:
    return (float(rng.uniform(5.0, 60.0)), float(rng.uniform(-0.02, 0.02)),
            float(rng.uniform(-0.02, 0.02)))


def city_origin(rng: np.random.Generator) -> np.ndarray:
    """A point thousands of metres from the city origin, like AV2's city frames."""
    return rng.uniform(800.0, 6000.0, size=2) * rng.choice([-1.0, 1.0], size=2)


def build_intersection(rng: np.random.Generator, center: np.ndarray, legs: int) -> RoadNetwork:
    """A signalised junction of ``legs`` (3 or 4) arms, each 200 m long."""
    ids = _Ids(rng)
    base = float(rng.uniform(-np.pi, np.pi))
    angles = base + np.radians([0.0, 90.0, 180.0, 270.0][:legs]) + rng.uniform(-0.2, 0.2, legs)
    main, cross = _sample_axis(rng), _sample_axis(rng)
    # Arm 0 and 2 form the main through road; arm 1 (and 3) the cross road.
    axes = [(main, False), (cross, False), (main, True), (cross, True)][:legs]
    layouts = []
    for axis, flipped in axes:
        n_in, n_out = ((axis.lanes_backward, axis.lanes_forward) if flipped
                       else (axis.lanes_forward, axis.lanes_backward))
        park_in, park_out = axis.parking[::-1] if flipped else axis.parking
        layouts.append(_slots(axis, n_in, n_out, park_in, park_out, rng))
    half = [max(edge_in, -edge_out) for _, edge_in, edge_out, _ in layouts]
    order = np.argsort(wrap(angles - base))
    # Kerb-side lanes turn around a corner of radius ~ (radius - half width): keep it >= 8 m.
    radius = max(half) + 8.0
    for i in range(legs):
        a, b = order[i], order[(i + 1) % legs]
        gap = float(wrap(angles[b] - angles[a])) % (2 * np.pi)
        if gap < np.pi * 0.95:
            radius = max(radius, max(half[a], half[b]) / np.tan(gap / 2) + 2.0)
    arms = []
    for i, ((axis, _), (slots, edge_in, edge_out, parking)) in enumerate(
            zip(axes, layouts, strict=True)):
        bend = float(rng.uniform(-0.4, 0.4)) if rng.random() < 0.35 else 0.0
        zebra = None
        if rng.random() < 0.7:
            start = float(rng.uniform(0.5, 1.5))
            zebra = (start, start + float(rng.uniform(3.0, 4.5)))
        stop_s = (zebra[1] if zebra else 0.0) + 1.0
        arms.append(Arm(center + radius * unit(angles[i]), float(angles[i]), bend / 200.0, 200.0,
                        slots, edge_in, edge_out, parking, zebra, stop_s,
                        _breaks(rng, stop_s + float(rng.uniform(12.0, 25.0)), 200.0),
                        axis.speed_limit, i % 2))
    opposite: list[int | None] = [(i + 2) % 4 if legs == 4 else {0: 2, 2: 0}.get(i)
                                  for i in range(legs)]
    network = RoadNetwork("cross" if legs == 4 else "tee", center, arms, {}, [], [], [],
                          opposite, _ground(rng))
    for arm, (axis, _) in zip(arms, axes, strict=True):
        _arm_lanes(arm, axis, ids, network.lanes, near_junction=True)
    _junction_lanes(network, ids)
    corners = np.concatenate([arm.at(np.zeros(2), np.array([arm.edge_in, arm.edge_out]))
                              for arm in arms])
    hull = corners[ConvexHull(corners).vertices]
    network.drivable.append((ids(), hull))
    for arm in arms:
        network.drivable.extend(_piece_polygons(arm, ids))
        if arm.crosswalk:
            network.crosswalks.append(_crosswalk(arm, ids))
    return network


def build_road(rng: np.random.Generator, center: np.ndarray) -> RoadNetwork:
    """A 400 m multi-lane road (at least two lanes one way) centred on ``center``."""
    ids = _Ids(rng)
    axis = _sample_axis(rng)
    if axis.lanes_forward + axis.lanes_backward < 3:
        axis = _Axis(2, axis.lanes_backward, axis.width, axis.bike, axis.bus, axis.parking,
                     axis.median, "DOUBLE_SOLID_YELLOW", axis.speed_limit)
    slots, edge_in, edge_out, parking = _slots(axis, axis.lanes_forward, axis.lanes_backward,
                                               *axis.parking, rng)
    heading = float(rng.uniform(-np.pi, np.pi))
    bend = float(rng.uniform(-1.2, 1.2)) if rng.random() < 0.5 else 0.0
    length = 400.0
    # Start the arc so that its midpoint lies on ``center``.
    mid = arc(np.zeros(2), heading, bend / length, np.array([length / 2]))[0][0]
    origin = center - mid
    zebra = None
    if rng.random() < 0.3:
        start = float(rng.uniform(150.0, 250.0))
        zebra = (start, start + float(rng.uniform(3.0, 4.5)))
    arm = Arm(origin, heading, bend / length, length, slots, edge_in, edge_out, parking, zebra,
              0.0, _breaks(rng, float(rng.uniform(20.0, 50.0)), length), axis.speed_limit, -1)
    network = RoadNetwork("road", center, [arm], {}, [], [], [], [None], _ground(rng))
    _arm_lanes(arm, axis, ids, network.lanes, near_junction=False)
    network.drivable.extend(_piece_polygons(arm, ids))
    if zebra:
        network.crosswalks.append(_crosswalk(arm, ids))
    return network


def build_network(rng: np.random.Generator) -> RoadNetwork:
    """A random world: 4-way (45 %), 3-way (35 %) junction or a plain road (20 %)."""
    center = city_origin(rng)
    kind = rng.choice(["cross", "tee", "road"], p=[0.45, 0.35, 0.2])
    if kind == "road":
        return build_road(rng, center)
    return build_intersection(rng, center, 4 if kind == "cross" else 3)

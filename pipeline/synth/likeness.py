"""AV2-likeness: a few statistics of tracks and scenes, each with a band a synthetic world
should fall into given the real AV2 figure.

Everything is computed from the files alone (the scenario parquet, the map JSON through
``av2``'s map API), by the same code for a real and a synthetic root. The rows:

* position residual (lateral / along): per moving-vehicle track, the position minus an
  11-step Savitzky-Golay (quadratic) fit, split along the fit's tangent; per track the robust
  scale ``1.4826 * median |r|``; median over tracks (mm). A track of white noise of std ``s``
  reads ``0.89 s`` (the fit itself takes up ``1 - 0.89**2`` of the noise's variance).
* heading residual: the same fit on the unwrapped heading; per track the RMS; median (deg).
* heading minus direction of motion (the velocity columns' angle), over the same rows: per track
  the |mean| (bias) and the std (spread); median over tracks (deg).
* lateral offset from the lane centre: signed distance to the nearest lane centreline running
  within 30 deg of the direction of motion (gated at 2 m), per moving-vehicle track the median
  absolute deviation about its own median; median over tracks (m).
* tracks, scored agents (category 2) per scenario (mean; tracks also min-max); the share of
  scored agents that never leave a 2 m circle around their first position.
* tracks appearing (first row at 41-59) or disappearing (last row at 40-58, before the file's
  last step) during steps 40-59, per scenario (mean).
* focal speed at t = step 49 from the velocity columns, median over scenarios.
* endpoint change (raw / smoothed): see ``endpoint_change``; mean over the focal and scored
  agents that moved at least 1 m during the last observed second.

The two kinds of residual use different per-track scales on purpose. The Pittsburgh log has
a timing hole at one instant (every moving track takes two half-length steps there), which
puts along-track residuals of 0.1-0.3 m into each track that spans it; an RMS would report
that hole, a median reads the noise floor. Those tracks' headings are piecewise linear (box
yaw between keyframes), so most heading residuals are exactly 0 and a median would read 0;
the RMS keeps the kinks.

Only scenarios with a future (a row at step 109) are measured, so that counts over steps
40-59 mean the same in every file; the test split is skipped.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from scipy.signal import savgol_filter

from model.variant import BENCHMARK_OBSERVED, TOTAL_STEPS
from pipeline.synth.geometry import arc, wrap
from pipeline.synth.params import DT

LAST_OBSERVED = BENCHMARK_OBSERVED - 1  # t = 49
SMOOTH_WINDOW, SMOOTH_ORDER = 11, 2
MOVING_SPEED = 1.0  # m/s, from the positions' central differences
MIN_SAMPLES = 10  # rows a track needs for a per-track figure
LANE_GATE = 2.0  # m: farther from every aligned centreline, the vehicle is not on a lane
LANE_ANGLE = np.radians(30.0)
CHURN_FIRST, CHURN_LAST = 40, 59
STILL_RADIUS = 2.0  # m: parked boxes jitter by cm, a creeping queue moves more
FRAMES = 10  # frames t-9..t of the endpoint change
HORIZON = 60  # steps after t: every frame predicts the position at step t + 60
CHORD = 10  # steps of each chord the CTRV state is read from (1 s)
VEHICLES = ("vehicle", "bus")
SCORED = 2
_COLUMNS = ["track_id", "object_type", "object_category", "timestep", "position_x",
            "position_y", "heading", "velocity_x", "velocity_y", "focal_track_id"]


@dataclass(frozen=True)
class Track:
    """One track's rows, steps ascending: ``steps`` ``(T,)``, ``xy`` ``(T, 2)``, ``heading``
    ``(T,)``, ``velocity`` ``(T, 2)``."""

    track_id: str
    object_type: str
    category: int
    steps: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    velocity: np.ndarray


def read_tracks(parquet: Path) -> tuple[list[Track], str]:
    """The tracks of a scenario file and its focal track id."""
    table = pq.read_table(parquet, columns=_COLUMNS).to_pydict()
    ids = np.array(table["track_id"])
    step = np.array(table["timestep"])
    order = np.lexsort((step, ids))
    ids, step = ids[order], step[order]
    xy = np.stack([table["position_x"], table["position_y"]], axis=1)[order]
    vel = np.stack([table["velocity_x"], table["velocity_y"]], axis=1)[order]
    heading = np.array(table["heading"])[order]
    kind = np.array(table["object_type"])[order]
    category = np.array(table["object_category"])[order]
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    ends = np.r_[starts[1:], len(ids)]
    tracks = [Track(str(ids[a]), str(kind[a]), int(category[a]), step[a:b], xy[a:b],
                    heading[a:b], vel[a:b]) for a, b in zip(starts, ends, strict=True)]
    return tracks, str(table["focal_track_id"][0])


def smooth(x: np.ndarray) -> np.ndarray:
    """The 11-step quadratic Savitzky-Golay fit of ``x`` ``(T, ...)`` along time; the ends
    come from the polynomial fitted to the first or last 11 steps (nothing past the end)."""
    return savgol_filter(x, SMOOTH_WINDOW, SMOOTH_ORDER, axis=0)


def speed(xy: np.ndarray) -> np.ndarray:
    """Speed ``(T,)`` of positions ``(T, 2)`` from central differences (m/s)."""
    return np.linalg.norm(np.gradient(xy, axis=0), axis=1) / DT


def robust_scale(x: np.ndarray) -> float:
    """``1.4826 * median |x|``: the std of zero-mean normal samples, blind to rare spikes."""
    return float(1.4826 * np.median(np.abs(x)))


def _fit_rows(track: Track) -> np.ndarray:
    """Rows ``(T,)`` where a residual means something: moving, and 5 steps from either end
    (the fit there leans on one side only)."""
    rows = speed(track.xy) > MOVING_SPEED
    half = SMOOTH_WINDOW // 2
    rows[:half] = rows[-half:] = False
    return rows


def position_residual(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lateral (left positive) and along-track residuals ``(T,)`` of ``xy`` ``(T, 2)`` against
    its smoothing fit, in the fit's tangent frame."""
    fit = smooth(xy)
    tangent = np.gradient(fit, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True) + 1e-12
    r = xy - fit
    along = (r * tangent).sum(axis=1)
    lateral = tangent[:, 0] * r[:, 1] - tangent[:, 1] * r[:, 0]
    return lateral, along


def track_residuals(track: Track) -> tuple[float, float, float] | None:
    """Lateral and along position scale (m) and heading RMS (rad) of a track, or None when it
    has fewer than ``MIN_SAMPLES`` usable rows."""
    if len(track.steps) < SMOOTH_WINDOW or np.any(np.diff(track.steps) != 1):
        return None
    rows = _fit_rows(track)
    if rows.sum() < MIN_SAMPLES:
        return None
    lateral, along = position_residual(track.xy)
    heading = np.unwrap(track.heading)
    dh = (heading - smooth(heading))[rows]
    return (robust_scale(lateral[rows]), robust_scale(along[rows]),
            float(np.sqrt(np.mean(dh ** 2))))


def heading_offset(track: Track) -> tuple[float, float] | None:
    """|mean| and std (rad) of heading minus the velocity's angle over the moving rows (away
    from the ends too, where a finite-difference velocity is one-sided)."""
    if len(track.steps) < SMOOTH_WINDOW:
        return None
    rows = _fit_rows(track)
    if rows.sum() < MIN_SAMPLES:
        return None
    motion = np.arctan2(track.velocity[rows, 1], track.velocity[rows, 0])
    d = wrap(track.heading[rows] - motion)
    return float(abs(d.mean())), float(d.std())


def lane_segments(map_json: Path) -> np.ndarray:
    """Every lane centreline of a map as straight pieces ``(S, 2, 2)`` (start, end), the
    centrelines as ``av2``'s map API infers them from the lane boundaries."""
    from av2.map.map_api import ArgoverseStaticMap

    world = ArgoverseStaticMap.from_json(map_json)
    pieces = []
    for lane_id in world.vector_lane_segments:
        line = world.get_lane_segment_centerline(lane_id)[:, :2]
        pieces.append(np.stack([line[:-1], line[1:]], axis=1))
    return np.concatenate(pieces) if pieces else np.zeros((0, 2, 2))


def lane_offsets(xy: np.ndarray, direction: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Signed offsets ``(N,)`` (left positive) of points ``xy`` ``(N, 2)`` moving along
    ``direction`` ``(N,)`` (rad) from the nearest centreline piece of ``segments``
    ``(S, 2, 2)`` within ``LANE_ANGLE`` of it; NaN past ``LANE_GATE`` or with none aligned."""
    out = np.full(len(xy), np.nan)
    if not len(xy) or not len(segments):
        return out
    # Pieces near the points only: the Pittsburgh maps cover a whole log.
    low, high = xy.min(axis=0) - 3 * LANE_GATE, xy.max(axis=0) + 3 * LANE_GATE
    near = np.all((segments.min(axis=1) <= high) & (segments.max(axis=1) >= low), axis=1)
    if not near.any():
        return out
    start, d = segments[near, 0], segments[near, 1] - segments[near, 0]
    length = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
    u = d / length[:, None]
    angle = np.arctan2(u[:, 1], u[:, 0])
    for i in range(0, len(xy), 512):  # bounded (points x pieces) arrays
        p, h = xy[i:i + 512, None], direction[i:i + 512, None]
        rel = p - start
        s = np.clip((rel * u).sum(-1), 0.0, length)
        dist = np.linalg.norm(rel - s[..., None] * u, axis=-1)
        dist[np.abs(wrap(angle - h)) > LANE_ANGLE] = np.inf
        best = dist.argmin(axis=1)
        rows = np.arange(len(best))
        side = u[best, 0] * rel[rows, best, 1] - u[best, 1] * rel[rows, best, 0]
        out[i:i + 512] = np.where(dist[rows, best] <= LANE_GATE, side, np.nan)
    return out


def ctrv_endpoint(history: np.ndarray, ahead: int) -> np.ndarray:
    """The position ``(2,)`` ``ahead`` steps after the last row of ``history`` ``(n, 2)``
    (n >= 2 * CHORD + 1) under constant turn rate and speed.

    The state comes from the last two 1-s chords: the turn rate from the angle between them;
    on a circle the chord runs half a chord's turn behind the tangent at its end and is
    ``sinc`` shorter than the arc, so both are corrected and a track that is itself a CTRV
    path (a straight line included) is continued exactly.
    """
    c1 = history[-1] - history[-1 - CHORD]
    c0 = history[-1 - CHORD] - history[-1 - 2 * CHORD]
    turn = float(wrap(np.arctan2(c1[1], c1[0]) - np.arctan2(c0[1], c0[0])))
    arc_length = float(np.linalg.norm(c1)) / np.sinc(turn / 2 / np.pi)
    if arc_length < 1e-9:
        return history[-1].copy()
    heading = float(np.arctan2(c1[1], c1[0])) + turn / 2
    travel = arc_length / CHORD * ahead
    return arc(history[-1], heading, turn / arc_length, np.array([travel]))[0][0]


def endpoint_change(xy: np.ndarray, smoothed: bool) -> float:
    """Mean move (m) of the CTRV-predicted position at step t + ``HORIZON`` between
    consecutive frames, ``xy`` ``(n, 2)`` the track up to t (its last row), n >= 30.

    Each of the frames t-9..t predicts the same instant from its own history; a steady
    predictor moves little from frame to frame. ``smoothed``: each frame smooths its own
    history first (``smooth``, which uses nothing after that frame).
    """
    n = len(xy)
    ends = []
    for last in range(n - FRAMES, n):
        history = xy[:last + 1]
        if smoothed:
            history = smooth(history)
        ends.append(ctrv_endpoint(history, n - 1 + HORIZON - last))
    return float(np.linalg.norm(np.diff(ends, axis=0), axis=1).mean())


@dataclass
class ScenarioLikeness:
    """Per-scenario counts and per-track samples (SI units: m, rad, m/s)."""

    tracks: int
    scored: int
    scored_still: int
    churn: int
    focal_speed: float
    residual_lateral: list[float] = field(default_factory=list)
    residual_along: list[float] = field(default_factory=list)
    heading_residual: list[float] = field(default_factory=list)
    heading_bias: list[float] = field(default_factory=list)
    heading_spread: list[float] = field(default_factory=list)
    lane_mad: list[float] = field(default_factory=list)
    endpoint_raw: list[float] = field(default_factory=list)
    endpoint_smoothed: list[float] = field(default_factory=list)


def measure_scenario(parquet: Path) -> ScenarioLikeness | None:
    """The statistics of one scenario (its map beside it), or None without a future."""
    tracks, focal_id = read_tracks(parquet)
    final = max(int(t.steps[-1]) for t in tracks)
    if final < TOTAL_STEPS - 1:
        return None
    focal = next(t for t in tracks if t.track_id == focal_id)
    at_t = np.flatnonzero(focal.steps == LAST_OBSERVED)
    scored = [t for t in tracks if t.category == SCORED]
    still = sum(np.linalg.norm(t.xy - t.xy[0], axis=1).max() < STILL_RADIUS for t in scored)
    # A track present at 40-59 but not throughout appears or ends inside the window.
    churn = sum((CHURN_FIRST < t.steps[0] <= CHURN_LAST)
                or (CHURN_FIRST <= t.steps[-1] < CHURN_LAST) for t in tracks)
    out = ScenarioLikeness(len(tracks), len(scored), int(still), int(churn),
                           float(np.linalg.norm(focal.velocity[at_t[0]])) if len(at_t)
                           else float("nan"))

    sid = parquet.stem.removeprefix("scenario_")
    segments = lane_segments(parquet.parent / f"log_map_archive_{sid}.json")
    for track in tracks:
        if track.object_type not in VEHICLES or len(track.steps) < SMOOTH_WINDOW:
            continue
        residuals = track_residuals(track)
        if residuals is not None:
            out.residual_lateral.append(residuals[0])
            out.residual_along.append(residuals[1])
            out.heading_residual.append(residuals[2])
        offset = heading_offset(track)
        if offset is not None:
            out.heading_bias.append(offset[0])
            out.heading_spread.append(offset[1])
        rows = speed(track.xy) > MOVING_SPEED
        if rows.sum() >= MIN_SAMPLES:
            v = track.velocity[rows]
            lane = lane_offsets(track.xy[rows], np.arctan2(v[:, 1], v[:, 0]), segments)
            lane = lane[np.isfinite(lane)]
            if len(lane) >= MIN_SAMPLES:
                out.lane_mad.append(float(np.median(np.abs(lane - np.median(lane)))))

    first = LAST_OBSERVED - FRAMES + 1 - 2 * CHORD
    for track in tracks:
        if track.category < SCORED:
            continue
        keep = (track.steps >= first) & (track.steps <= LAST_OBSERVED)
        xy = track.xy[keep]
        if len(xy) != LAST_OBSERVED - first + 1 or np.linalg.norm(xy[-1] - xy[-1 - CHORD]) < 1:
            continue  # not tracked throughout, or not moving at t (1 m in the last second)
        out.endpoint_raw.append(endpoint_change(xy, smoothed=False))
        out.endpoint_smoothed.append(endpoint_change(xy, smoothed=True))
    return out


@dataclass(frozen=True)
class Band:
    """The accepted range of a synthetic figure given the real one: factors of it
    (``additive`` False) or points added to it (``additive``, for shares in %)."""

    low: float
    high: float
    additive: bool
    reason: str

    def limits(self, real: float) -> tuple[float, float]:
        if self.additive:
            return max(real + self.low, 0.0), min(real + self.high, 100.0)
        return real * self.low, real * self.high

    def contains(self, real: float, synthetic: float) -> bool:
        low, high = self.limits(real)
        return bool(low <= synthetic <= high)

    def text(self) -> str:
        if self.additive:
            return f"{self.low:+.0f}/{self.high:+.0f} pp"
        return f"x{_factor(self.low)}-x{_factor(self.high)}"


def _factor(x: float) -> str:
    """``1/3`` rather than ``0.333333``."""
    if 0 < x < 1 and abs(1 / x - round(1 / x)) < 1e-9:
        return f"1/{round(1 / x)}"
    return f"{x:g}"


#: The bands, one reason each. The real column is 4 scenes: 1 genuine AV2 scenario (Austin)
#: and 3 overlapping 11-s windows of one Pittsburgh log (the same cars, converted from sensor
#: annotations), so each real figure is one or two sources' value, not AV2's distribution;
#: the bands check the order of magnitude and the direction, nothing finer.
BANDS: dict[str, Band] = {
    "residual_lateral": Band(1 / 3, 3.0, False,
                             "~60 tracks of 2 sources (tracker, annotations): order only"),
    "residual_along": Band(1 / 3, 3.0, False, "as lateral; the median skips the timing hole"),
    "heading_residual": Band(1 / 3, 3.0, False, "box yaw vs tracker yaw: order only"),
    "heading_bias": Band(1 / 3, 3.0, False, "~60 tracks, but 3 scenes share their cars"),
    "heading_spread": Band(0.5, 2.0, False, "~60 tracks; a spread is steadier than a bias"),
    "lane_mad": Band(0.5, 2.0, False, "~50 tracks on 2 maps"),
    "tracks": Band(0.5, 2.0, False, "the 4 scenes span x0.5-x1.3 of the mean"),
    "scored": Band(0.5, 2.0, False,
                   "3 scenes use the converter's score-every-full-track rule, Austin has 1"),
    "scored_still": Band(-25.0, 25.0, True,
                         "~100 agents, but the same parked cars thrice, and that rule"),
    "churn": Band(0.5, 2.0, False, "the 4 scenes read 5-20: x0.35-x1.4 of the mean"),
    "focal_speed": Band(0.5, 2.0, False, "a median of 4 focal agents (1.9-9.6 m/s)"),
    "endpoint_raw": Band(0.5, 2.0, False, "~35 agents of 2 sources"),
    "endpoint_smoothed": Band(0.5, 2.0, False, "~35 agents of 2 sources"),
}


@dataclass(frozen=True)
class Figure:
    """A dataset's value of one statistic (in the row's unit), with an optional range."""

    value: float
    low: float | None = None
    high: float | None = None


def _median(name: str, scale: float) -> Callable[[Sequence[ScenarioLikeness]], Figure]:
    """The median of pooled per-track samples, times ``scale`` (to the row's unit)."""
    def aggregate(stats: Sequence[ScenarioLikeness]) -> Figure:
        samples = [x for s in stats for x in getattr(s, name)]
        return Figure(scale * float(np.median(samples)) if samples else float("nan"))
    return aggregate


def _mean(name: str, spread: bool = False) -> Callable[[Sequence[ScenarioLikeness]], Figure]:
    """The mean of a per-scenario count or of pooled per-track samples (``spread``: with
    their min and max)."""
    def aggregate(stats: Sequence[ScenarioLikeness]) -> Figure:
        samples = np.array([x for s in stats for x in np.atleast_1d(getattr(s, name))], float)
        if not len(samples):
            return Figure(float("nan"))
        if spread:
            return Figure(float(samples.mean()), float(samples.min()), float(samples.max()))
        return Figure(float(samples.mean()))
    return aggregate


def _still_share(stats: Sequence[ScenarioLikeness]) -> Figure:
    scored = sum(s.scored for s in stats)
    return Figure(100.0 * sum(s.scored_still for s in stats) / scored if scored
                  else float("nan"))


def _focal_speed(stats: Sequence[ScenarioLikeness]) -> Figure:
    speeds = [s.focal_speed for s in stats if np.isfinite(s.focal_speed)]
    return Figure(float(np.median(speeds)) if speeds else float("nan"))


@dataclass(frozen=True)
class Statistic:
    """One row of the likeness table: how to compute, show and judge it."""

    key: str
    name: str
    unit: str
    digits: int
    aggregate: Callable[[Sequence[ScenarioLikeness]], Figure]

    @property
    def band(self) -> Band:
        return BANDS[self.key]

    def show(self, figure: Figure) -> str:
        text = f"{figure.value:.{self.digits}f}"
        if figure.low is not None:
            text += f" ({figure.low:.0f}-{figure.high:.0f})"
        return text


_DEG = float(np.degrees(1.0))
STATISTICS: tuple[Statistic, ...] = (
    Statistic("residual_lateral", "moving vehicles: position residual, lateral", "mm", 1,
              _median("residual_lateral", 1000.0)),
    Statistic("residual_along", "moving vehicles: position residual, along", "mm", 1,
              _median("residual_along", 1000.0)),
    Statistic("heading_residual", "moving vehicles: heading residual (RMS)", "deg", 3,
              _median("heading_residual", _DEG)),
    Statistic("heading_bias", "heading - motion direction: per-track bias", "deg", 2,
              _median("heading_bias", _DEG)),
    Statistic("heading_spread", "heading - motion direction: spread in a track", "deg", 2,
              _median("heading_spread", _DEG)),
    Statistic("lane_mad", "lateral offset from lane centre: MAD in a track", "m", 3,
              _median("lane_mad", 1.0)),
    Statistic("tracks", "tracks per scenario (min-max)", "", 1, _mean("tracks", spread=True)),
    Statistic("scored", "scored agents per scenario", "", 1, _mean("scored")),
    Statistic("scored_still", "scored agents that do not move", "%", 0, _still_share),
    Statistic("churn", "tracks appearing/disappearing in steps 40-59", "", 1, _mean("churn")),
    Statistic("focal_speed", "focal speed at step 49, median", "m/s", 1, _focal_speed),
    Statistic("endpoint_raw", "CTRV endpoint change per frame, raw", "m", 2,
              _mean("endpoint_raw")),
    Statistic("endpoint_smoothed", "CTRV endpoint change per frame, smoothed", "m", 2,
              _mean("endpoint_smoothed")),
)


@dataclass(frozen=True)
class Row:
    """One compared statistic: both figures, the band's limits, and whether synthetic is in."""

    statistic: Statistic
    real: Figure
    synthetic: Figure

    @property
    def limits(self) -> tuple[float, float]:
        return self.statistic.band.limits(self.real.value)

    @property
    def inside(self) -> bool:
        return self.statistic.band.contains(self.real.value, self.synthetic.value)

    def as_json(self) -> dict:
        s = self.statistic
        return {"key": s.key, "name": s.name, "unit": s.unit,
                "real": _figure_json(self.real), "synthetic": _figure_json(self.synthetic),
                "band": [x if np.isfinite(x) else None for x in self.limits],
                "band_rule": s.band.text(),
                "band_reason": s.band.reason, "inside": self.inside}


def _figure_json(figure: Figure) -> float | dict | None:
    value = figure.value if np.isfinite(figure.value) else None
    if figure.low is None:
        return value
    return {"value": value, "min": figure.low, "max": figure.high}


def measure(files: Sequence[Path]) -> list[ScenarioLikeness]:
    """The scenarios of ``files`` that have a future, measured."""
    return [s for s in map(measure_scenario, files) if s is not None]


def compare(real: Sequence[ScenarioLikeness], synthetic: Sequence[ScenarioLikeness]
            ) -> list[Row]:
    """Every statistic of both datasets, in ``STATISTICS`` order."""
    return [Row(s, s.aggregate(real), s.aggregate(synthetic)) for s in STATISTICS]


def likeness_table(rows: Sequence[Row]) -> str:
    """A plain-text table: statistic | real | synthetic | band | in/OUT."""
    cells = [(f"{r.statistic.name}" + (f" ({r.statistic.unit})" if r.statistic.unit else ""),
              r.statistic.show(r.real), r.statistic.show(r.synthetic),
              f"{r.statistic.band.text()}: {r.limits[0]:.{r.statistic.digits}f}-"
              f"{r.limits[1]:.{r.statistic.digits}f}", "in" if r.inside else "OUT")
             for r in rows]
    head = ("AV2-likeness statistic", "real", "synthetic", "band", "")
    widths = [max(len(c[i]) for c in [head, *cells]) for i in range(5)]
    lines = ["  ".join(f"{c:<{w}}" for c, w in zip(head, widths, strict=True)).rstrip(),
             "-" * (sum(widths) + 8)]
    lines += ["  ".join(f"{c:<{w}}" for c, w in zip(cell, widths, strict=True)).rstrip()
              for cell in cells]
    return "\n".join(lines)

"""Read one AV2 scenario (parquet + map JSON) into a window-independent ``ScenarioRecord``.

Everything is vectorised: the parquet columns are decoded by a numba reader
(``parquet.read_flat``, ~0.3-0.5 ms a file against ~1 ms for pyarrow, which reads the
layouts it declines) and the map JSON is parsed by a small numba scanner that writes
polyline points straight into arrays (the stdlib parser alone costs ~5 ms on a whole-city
map, av2's object-per-point loaders ~20 ms).
The map features follow the reference QCNet preprocessing bit for bit: float32 city
coordinates, polygons ordered lanes, crosswalks, reversed crosswalks, and the same float
operations in the same order (see ``build_map_features``).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import zlib
from dataclasses import dataclass, field, fields
from functools import cached_property
from pathlib import Path
from typing import NamedTuple

import numba as nb
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from av2.datasets.motion_forecasting.data_schema import ObjectType, TrackCategory
from av2.geometry.interpolate import compute_midpoint_line
from av2.map.lane_segment import LaneMarkType, LaneType
from numba.extending import intrinsic

from pipeline.config import BENCHMARK_OBSERVED, TOTAL_STEPS
from pipeline.shards.errors import ScenarioError
from pipeline.shards.parquet import read_file, read_flat
from pipeline.shards.words import (
    bit_length,
    bits_float,
    count_trailing_zeros,
    load64,
    mul_high,
)

#: Category vocabularies in the index order of the reference (and of its embedding tables).
VOCABS: dict[str, tuple[str, ...]] = {
    "agent_type": tuple(t.value for t in ObjectType),
    "agent_category": tuple(c.name for c in TrackCategory),
    "polygon_type": tuple(t.value for t in LaneType) + ("PEDESTRIAN",),
    "polygon_is_intersection": ("True", "False", "None"),
    "point_type": tuple(m.value for m in LaneMarkType) + ("CROSSWALK", "CENTERLINE"),
    "point_side": ("LEFT", "RIGHT", "CENTER"),
    "polygon_to_polygon_type": ("NONE", "PRED", "SUCC", "LEFT", "RIGHT"),
}
_PEDESTRIAN = VOCABS["polygon_type"].index("PEDESTRIAN")
_NO_INTERSECTION = VOCABS["polygon_is_intersection"].index("None")
_CROSSWALK = VOCABS["point_type"].index("CROSSWALK")
_CENTERLINE = VOCABS["point_type"].index("CENTERLINE")
_LEFT, _RIGHT, _CENTER = range(3)  # point sides, in VOCABS["point_side"] order
_PRED, _SUCC, _LEFT_NEIGHBOUR, _RIGHT_NEIGHBOUR = range(1, 5)  # polygon_to_polygon types
_AV_ID = "AV"

_DICTIONARY_COLUMNS = ("track_id", "object_type", "focal_track_id", "city", "scenario_id")
_FLOAT_COLUMNS = ("position_x", "position_y", "heading", "velocity_x", "velocity_y")
# Per-scenario constants (the reference reads row 0); read as dictionaries when read at all.
_CONSTANT_COLUMNS = ("focal_track_id", "city", "scenario_id", "num_timestamps")
# The columns a record needs and how ``read_flat`` reads each (the pyarrow path reads the same).
_FLAT_COLUMNS = {"track_id": "string", "object_type": "string", "object_category": "int",
                 "timestep": "int", **dict.fromkeys(_FLOAT_COLUMNS, "float"),
                 **dict.fromkeys(_CONSTANT_COLUMNS, "first")}
_COLUMNS = tuple(_FLAT_COLUMNS)


# --------------------------------------------------------------------------------------------
# The record
# --------------------------------------------------------------------------------------------

class _Padded(NamedTuple):
    observed: np.ndarray  # [N, 2S] bool
    position: np.ndarray  # [N, 2S, 3] float32
    velocity: np.ndarray  # [N, 2S, 3] float32
    heading: np.ndarray  # [N, 2S] float32
    seen_before: np.ndarray  # [N, S + 1] int32: observed steps before each step


@dataclass(eq=False)
class ScenarioRecord:
    """One scenario, window-independent: all tracks over all steps plus the map sources.

    ``N`` tracks in order of first appearance in the parquet rows (the reference's agent
    order), ``S = TOTAL_STEPS`` steps (steps the file lacks are unobserved), ``L`` lanes and
    ``C`` crosswalks in map-file order. Per-step arrays are zero where unobserved.
    ``map_features`` derives the reference map inputs from the stored polylines.
    """

    scenario_id: str
    city: str
    num_steps: int  # steps present in the file: TOTAL_STEPS, or BENCHMARK_OBSERVED on test
    focal_index: int
    av_index: int
    track_id: np.ndarray  # [N] str
    track_type: np.ndarray  # [N] uint8, index into VOCABS["agent_type"]
    track_category: np.ndarray  # [N] uint8, TrackCategory value
    observed: np.ndarray  # [N, S] bool: the parquet has a row for (track, step)
    position: np.ndarray  # [N, S, 2] float32 city x, y
    heading: np.ndarray  # [N, S] float32
    velocity: np.ndarray  # [N, S, 2] float32
    lane_points: np.ndarray  # [sum(lane_counts), 3] float32: per lane left, right, centreline
    lane_counts: np.ndarray  # [L, 3] int32 points of left boundary, right boundary, centreline
    lane_type: np.ndarray  # [L] uint8, index into VOCABS["polygon_type"]
    lane_is_intersection: np.ndarray  # [L] uint8, index into VOCABS["polygon_is_intersection"]
    lane_mark_type: np.ndarray  # [L, 2] uint8 left, right mark, index into VOCABS["point_type"]
    crosswalk_points: np.ndarray  # [sum(crosswalk_counts), 3] float32: per crosswalk edge1, 2
    crosswalk_counts: np.ndarray  # [C, 2] int32 points of edge1, edge2
    topology_edge_index: np.ndarray  # [2, E] int64 neighbour polygon -> lane polygon
    topology_type: np.ndarray  # [E] uint8, index into VOCABS["polygon_to_polygon_type"]
    source: Path | None = field(default=None, compare=False)  # the parquet, when read from disk
    # ``fingerprint`` of the parquet and the map JSON by name, when read from disk.
    fingerprints: dict[str, str] | None = field(default=None, compare=False)

    @cached_property
    def map_features(self) -> dict[str, np.ndarray]:
        """The reference's ``map_polygon__*``, ``map_point__*`` and edge arrays (computed once)."""
        return build_map_features(self)

    @cached_property
    def padded(self) -> _Padded:
        """Per-step arrays zero-padded to ``2 * TOTAL_STEPS`` steps, z = 0 added: any window
        (current step < TOTAL_STEPS, F <= TOTAL_STEPS) is then one slice, built once."""
        return _Padded(*_pad_tracks(self.observed, self.position, self.velocity, self.heading))

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Every stored field as a flat dict of numpy arrays (scalars and strings 0-d)."""
        out = {}
        for f in fields(self):
            if f.name in _FILE_FIELDS:
                continue
            value = getattr(self, f.name)
            out[f.name] = value if isinstance(value, np.ndarray) else np.asarray(value)
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> ScenarioRecord:
        """Inverse of ``to_arrays``."""
        kwargs = {}
        for f in fields(cls):
            if f.name in _FILE_FIELDS:
                continue
            value = arrays[f.name]
            if f.type in ("str", "int"):
                value = value.item()
            kwargs[f.name] = value
        return cls(**kwargs)

    def steps_observed(self, track: int, steps: np.ndarray | list[int]) -> np.ndarray:
        """Whether ``track`` is observed at each of ``steps`` (steps past the file: False)."""
        steps = np.asarray(steps)
        inside = (steps >= 0) & (steps < TOTAL_STEPS)
        return inside & self.observed[track, np.clip(steps, 0, TOTAL_STEPS - 1)]


_FILE_FIELDS = ("source", "fingerprints")  # about the files read, not stored in shards


def fingerprint(data: bytes | np.ndarray) -> str:
    """``<size>-<crc32>`` of a source file's bytes: cheap, and changes whenever they do."""
    return f"{len(data)}-{zlib.crc32(data):08x}"


@nb.njit(cache=True)
def _pad_tracks(observed, position, velocity, heading):
    """``ScenarioRecord.padded``: [N, S] arrays to [N, 2S] with z, and observed-step counts."""
    num_tracks, steps = observed.shape
    obs = np.zeros((num_tracks, 2 * steps), dtype=np.bool_)
    pos = np.zeros((num_tracks, 2 * steps, 3), dtype=np.float32)
    vel = np.zeros((num_tracks, 2 * steps, 3), dtype=np.float32)
    head = np.zeros((num_tracks, 2 * steps), dtype=np.float32)
    seen = np.zeros((num_tracks, steps + 1), dtype=np.int32)
    for k in range(num_tracks):
        for t in range(steps):
            obs[k, t] = observed[k, t]
            pos[k, t, 0] = position[k, t, 0]
            pos[k, t, 1] = position[k, t, 1]
            vel[k, t, 0] = velocity[k, t, 0]
            vel[k, t, 1] = velocity[k, t, 1]
            head[k, t] = heading[k, t]
            seen[k, t + 1] = seen[k, t] + observed[k, t]
    return obs, pos, vel, head, seen


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------

def scenario_paths(scenario_dir: Path) -> tuple[Path, Path]:
    """The parquet and map JSON the reference reads for ``<split>/<scenario_id>/``."""
    parquet = scenario_dir / f"scenario_{scenario_dir.name}.parquet"
    maps = sorted(scenario_dir.glob("log_map_archive_*.json"))
    map_json = maps[0] if maps else scenario_dir / f"log_map_archive_{scenario_dir.name}.json"
    return parquet, map_json


def load_scenario(scenario_dir: Path) -> ScenarioRecord:
    """Read ``<split>/<scenario_id>/`` into a record; raises ``ScenarioError`` on bad input."""
    scenario_dir = Path(scenario_dir)
    parquet, map_json = scenario_paths(scenario_dir)
    tracks, parquet_fingerprint = _read_tracks(parquet)
    lanes, map_fingerprint = _read_map(map_json)
    return ScenarioRecord(**tracks, **lanes, source=parquet,
                          fingerprints={"parquet": parquet_fingerprint, "map": map_fingerprint})


def _constants_from_statistics(meta: pq.FileMetaData, index: dict[str, int]) -> dict[str, object]:
    """Per-scenario constant columns whose row-group statistics say min == max everywhere.

    Reading those columns decodes a string per row for one value; AV2's own files carry
    statistics (the pandas/pyarrow writer's default), files without them are read.
    ``index`` maps column names to their positions in ``meta``.
    """
    out = {}
    groups = [meta.row_group(g) for g in range(meta.num_row_groups)]
    for name in _CONSTANT_COLUMNS:
        seen = set()
        for group in groups:
            stats = group.column(index[name]).statistics
            if stats is None or not stats.has_min_max or stats.null_count or \
                    stats.min != stats.max:
                break
            seen.add(stats.min)
        else:
            if len(seen) == 1:
                out[name] = seen.pop()
    return out


def _dictionary(column: pa.ChunkedArray) -> pa.DictionaryArray:
    """One dictionary array from a column read with ``read_dictionary``."""
    if column.num_chunks != 1:
        column = column.unify_dictionaries()
    return column.combine_chunks()


def _read_tracks(path: Path) -> tuple[dict, str]:
    """The agent half of a record from the scenario parquet, and the file's fingerprint."""
    if not path.is_file():
        raise ScenarioError(path, "missing scenario parquet")
    try:
        data = read_file(path)
    except OSError as err:
        raise ScenarioError(path, f"unreadable scenario parquet ({err})") from err
    columns = read_flat(data, _FLAT_COLUMNS)
    if columns is None:
        columns = _read_columns(path, data)
    return _tracks(path, columns), fingerprint(data)


def _read_columns(path: Path, data: np.ndarray) -> dict[str, object]:
    """``read_flat``'s columns read by pyarrow from the bytes ``data`` of ``path``: any valid
    Parquet file, and the reasons a file is not one."""
    try:
        parquet = pq.ParquetFile(pa.BufferReader(pa.py_buffer(data)),
                                 read_dictionary=list(_DICTIONARY_COLUMNS))
        meta = parquet.metadata
        # The Parquet schema's leaves, not schema_arrow: building that costs 30 us a file.
        index = {meta.schema.column(i).path: i for i in range(meta.num_columns)}
        missing = [c for c in _COLUMNS if c not in index]
        if missing:
            raise ScenarioError(path, f"missing columns {missing}")
        constants = _constants_from_statistics(meta, index)
        wanted = [c for c in _COLUMNS if c not in constants]
        table = parquet.read(columns=wanted, use_threads=False)
    except (OSError, pa.ArrowException) as err:
        raise ScenarioError(path, f"not a readable parquet file ({err})") from err
    columns: dict[str, object] = dict(constants)
    for name in wanted:
        column = table.column(name)
        if column.null_count:
            raise ScenarioError(path, f"null values in column {name}")
        numeric = pa.types.is_integer(column.type) or pa.types.is_floating(column.type)
        if (name in _FLOAT_COLUMNS and not numeric) or (
                name in ("timestep", "object_category", "num_timestamps")
                and not pa.types.is_integer(column.type)):
            raise ScenarioError(path, f"column {name} has type {column.type}")
        if name in _CONSTANT_COLUMNS:
            columns[name] = column[0].as_py() if len(column) else None
        elif name in _DICTIONARY_COLUMNS:
            strings = _dictionary(column)
            names = strings.dictionary.to_pylist()
            if len(set(names)) != len(names):  # a writer repeated values: encode them ourselves
                strings = pc.dictionary_encode(strings.cast(pa.string()))
                names = strings.dictionary.to_pylist()
            columns[name] = (strings.indices.to_numpy().astype(np.int64), names)
        else:
            dtype = np.float64 if name in _FLOAT_COLUMNS else np.int64
            columns[name] = np.ascontiguousarray(column.to_numpy(), dtype=dtype)
    return columns


def _tracks(path: Path, columns: dict[str, object]) -> dict:
    """Check and assemble the columns of ``path`` into the agent half of a record."""
    track_codes, names = columns["track_id"]
    if len(track_codes) == 0:
        raise ScenarioError(path, "no rows")
    type_codes, type_names = columns["object_type"]
    unknown = [t for t in type_names if t not in VOCABS["agent_type"]]
    if unknown:
        raise ScenarioError(path, f"unknown object type {unknown[0]!r}")
    type_lut = np.array([VOCABS["agent_type"].index(t) for t in type_names], dtype=np.uint8)

    timestep = columns["timestep"]
    # Codes number the ids in either reader's order (pyarrow's: the file's dictionary);
    # _assemble_tracks renumbers tracks by first appearance in the rows, the reference's.
    status, row, order, out = _assemble_tracks(
        track_codes, len(names), timestep, *(columns[name] for name in _FLOAT_COLUMNS))
    track_id = np.asarray(names, dtype=str)[order]
    if status == _BAD_STEP:
        raise ScenarioError(path, f"timestep {timestep[row]} outside 0..{TOTAL_STEPS - 1}")
    if status != _OK:
        what = (f"track {names[track_codes[row]]} at timestep {timestep[row]}")
        if status == _DUPLICATE:
            raise ScenarioError(path, f"duplicate rows for {what}")
        column = _FLOAT_COLUMNS[status - _NOT_FINITE]
        raise ScenarioError(path, f"NaN or infinite {column} for {what}")
    observed, position, velocity, heading, first_rows, present = out

    num_steps = int(present.sum())
    declared = int(columns["num_timestamps"])
    if (num_steps not in (TOTAL_STEPS, BENCHMARK_OBSERVED) or not present[:num_steps].all()
            or declared not in (num_steps, TOTAL_STEPS)):
        raise ScenarioError(path, f"wrong number of timestamps: rows cover {num_steps} distinct "
                            f"steps (file declares {declared}), expected steps 0..{TOTAL_STEPS - 1}"
                            f" or 0..{BENCHMARK_OBSERVED - 1}")
    # Type and category of a track are those of its first row, as in the reference.
    track_type = type_lut[type_codes[first_rows]]
    categories = columns["object_category"]
    known = [c.value for c in TrackCategory]  # 0..3
    if categories.min() < min(known) or categories.max() > max(known):
        bad = categories[(categories < min(known)) | (categories > max(known))][0]
        raise ScenarioError(path, f"unknown track category {bad}")
    category = categories[first_rows]

    focal_id = str(columns["focal_track_id"])
    focal = np.flatnonzero(track_id == focal_id)
    if focal.size == 0:
        raise ScenarioError(path, f"focal track {focal_id} has no rows")
    av = np.flatnonzero(track_id == _AV_ID)
    if av.size == 0:
        raise ScenarioError(path, "no AV track")
    return {
        "scenario_id": str(columns["scenario_id"]),
        "city": str(columns["city"]),
        "num_steps": num_steps,
        "focal_index": int(focal[0]),
        "av_index": int(av[0]),
        "track_id": track_id,
        "track_type": track_type,
        "track_category": category.astype(np.uint8),
        "observed": observed,
        "position": position,
        "heading": heading,
        "velocity": velocity,
    }


_OK, _BAD_STEP, _DUPLICATE, _NOT_FINITE = 0, 1, 2, 3  # + column index for _NOT_FINITE


@nb.njit(cache=True)
def _assemble_tracks(codes, num_codes, timestep, x, y, heading, vx, vy):
    """Scatter parquet rows into per-track, per-step arrays, checking them on the way.

    ``codes`` index the file's track dictionary; tracks are renumbered by first appearance.
    Returns (status, offending row, dictionary code of each track [N], (observed [N, S],
    position [N, S, 2], velocity [N, S, 2], heading [N, S], first row of each track [N],
    which steps have rows [S])). Values are rounded to float32 like torch's ``.float()``.
    """
    steps = TOTAL_STEPS
    track_of = np.full(num_codes, -1, dtype=np.int64)
    order = np.empty(num_codes, dtype=np.int64)
    first_rows = np.empty(num_codes, dtype=np.int64)
    num_tracks = 0
    for r in range(codes.size):
        if track_of[codes[r]] < 0:
            track_of[codes[r]] = num_tracks
            order[num_tracks] = codes[r]
            first_rows[num_tracks] = r
            num_tracks += 1
    observed = np.zeros((num_tracks, steps), dtype=np.bool_)
    position = np.zeros((num_tracks, steps, 2), dtype=np.float32)
    velocity = np.zeros((num_tracks, steps, 2), dtype=np.float32)
    head = np.zeros((num_tracks, steps), dtype=np.float32)
    present = np.zeros(steps, dtype=np.bool_)
    out = (observed, position, velocity, head, first_rows[:num_tracks], present)
    for r in range(codes.size):
        k = track_of[codes[r]]
        t = timestep[r]
        if t < 0 or t >= steps:
            return _BAD_STEP, r, order[:num_tracks], out
        if observed[k, t]:
            return _DUPLICATE, r, order[:num_tracks], out
        row = (np.float32(x[r]), np.float32(y[r]), np.float32(heading[r]),
               np.float32(vx[r]), np.float32(vy[r]))
        for j in range(5):
            if not np.isfinite(row[j]):
                return _NOT_FINITE + j, r, order[:num_tracks], out
        observed[k, t] = True
        present[t] = True
        position[k, t, 0] = row[0]
        position[k, t, 1] = row[1]
        head[k, t] = row[2]
        velocity[k, t, 0] = row[3]
        velocity[k, t, 1] = row[4]
    return _OK, -1, order[:num_tracks], out


# --------------------------------------------------------------------------------------------
# Map JSON: a numba scanner for the AV2 map schema
# --------------------------------------------------------------------------------------------
# The scanner validates the whole document as JSON, reads lane segments and pedestrian
# crossings into flat arrays and skips everything else (drivable areas). Numbers are parsed
# exactly (correctly rounded, as Python's float()): one IEEE operation when the decimal
# mantissa is at most 2**53 (Clinger's fast path), a 128-bit product (Eisel-Lemire) for up
# to 18 digits, and otherwise the number's byte span is handed back for float(). Errors
# raise ValueError(message).

def _name_table(names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    width = max(len(n) for n in names)
    table = np.zeros((len(names), width), dtype=np.uint8)
    for i, name in enumerate(names):
        table[i, :len(name)] = np.frombuffer(name.encode(), dtype=np.uint8)
    return table, np.array([len(n) for n in names], dtype=np.int64)


_TOP_KEYS = _name_table(("lane_segments", "pedestrian_crossings"))
# Every lane key is required: av2's LaneSegment.from_dict and the reference read them all.
_LANE_KEYS = _name_table(("id", "lane_type", "is_intersection", "left_lane_mark_type",
                          "right_lane_mark_type", "left_neighbor_id", "right_neighbor_id",
                          "predecessors", "successors", "left_lane_boundary",
                          "right_lane_boundary", "centerline"))
_CROSSWALK_KEYS = _name_table(("id", "edge1", "edge2"))
_LANE_TYPES = _name_table(tuple(t.value for t in LaneType))
_MARK_TYPES = _name_table(tuple(m.value for m in LaneMarkType))
_TRUE = np.frombuffer(b"true", dtype=np.uint8)
_FALSE = np.frombuffer(b"false", dtype=np.uint8)
_NULL = np.frombuffer(b"null", dtype=np.uint8)
_POW10 = np.array([float(10**k) for k in range(23)])  # the exact powers of ten in float64
_MAX_DEPTH = 64

# Columns of the per-lane integer table the scanner fills.
(_L_ID, _L_TYPE, _L_INTERSECTION, _L_LEFT_MARK, _L_RIGHT_MARK, _L_LEFT_NB, _L_RIGHT_NB,
 _L_PRED, _L_SUCC, _L_LEFT, _L_RIGHT, _L_CENTER) = range(12)  # same order as _LANE_KEYS
_L_LEFT_NB_SET, _L_RIGHT_NB_SET, _L_PRED_N, _L_SUCC_N = 12, 13, 14, 15
_L_LEFT_N, _L_RIGHT_N, _L_CENTER_N, _L_SEEN = 16, 17, 18, 19
_LANE_COLUMNS = 20
_C_ID, _C_EDGE1, _C_EDGE2, _C_EDGE1_N, _C_EDGE2_N, _C_SEEN = range(6)
# Counters: points, ids, fallback numbers, lanes, crosswalks.
_N_POINTS, _N_IDS, _N_FALLBACK, _N_LANES, _N_CROSSWALKS = range(5)


@nb.njit(cache=True, inline="always", _nrt=False)
def _ws(buf, i):
    n = buf.size
    while i < n:
        c = buf[i]
        if c != 32 and c != 10 and c != 13 and c != 9:
            return i
        i += 1
    return i


@nb.njit(cache=True, inline="always", _nrt=False)
def _peek(buf, i):
    if i >= buf.size:
        raise ValueError("unexpected end of file")
    return buf[i]


@nb.njit(cache=True, inline="always", _nrt=False)
def _expect(buf, i, char):
    i = _ws(buf, i)
    if _peek(buf, i) != char:
        raise ValueError("unexpected character")
    return i + 1


@nb.njit(cache=True, inline="always", _nrt=False)
def _string(buf, i):
    """(start, end) of the contents of the string opening at ``i``, and the index past it."""
    if _peek(buf, i) != 34:
        raise ValueError("expected a string")
    start = i + 1
    i = start
    while i < buf.size:
        c = buf[i]
        if c == 34:
            return start, i, i + 1
        if c < 32:
            raise ValueError("control character in string")
        i += 2 if c == 92 else 1
    raise ValueError("unterminated string")


@nb.njit(cache=True, inline="always", _nrt=False)
def _key(buf, i):
    """Parse ``"key":`` at ``i``; returns the key's span and the index past the colon."""
    s, e, i = _string(buf, _ws(buf, i))
    return s, e, _expect(buf, i, 58)


@nb.njit(cache=True, inline="always", _nrt=False)
def _lookup(buf, s, e, names, lengths):
    """Index of ``buf[s:e]`` in a name table, or -1."""
    m = e - s
    for k in range(lengths.size):
        if lengths[k] == m:
            j = 0
            while j < m and buf[s + j] == names[k, j]:
                j += 1
            if j == m:
                return k
    return -1


@nb.njit(cache=True, inline="always", _nrt=False)
def _literal(buf, i, word):
    for j in range(word.size):
        if _peek(buf, i + j) != word[j]:
            raise ValueError("invalid literal")
    return i + word.size


def _truncated_power_of_ten(q: int) -> int:
    """10**q as a 128-bit mantissa in [2**127, 2**128), rounded down."""
    if q >= 0:
        v = 10**q
        return v << (128 - v.bit_length())  # exact: 10**22 < 2**128
    d = 10**-q
    shift = 127 + d.bit_length()
    while (1 << shift) // d >= 1 << 128:
        shift -= 1
    return (1 << shift) // d


_POW10_128 = np.array([[_truncated_power_of_ten(q) >> 64, _truncated_power_of_ten(q) & (2**64 - 1)]
                       for q in range(-22, 23)], dtype=np.uint64)  # [q + 22]: high, low words
_U = np.uint64


@nb.njit(cache=True, inline="always", _nrt=False)
def _eisel_lemire(mantissa, exp10):
    """``mantissa * 10**exp10`` correctly rounded (0 < mantissa < 2**63, |exp10| <= 22), by
    the Eisel-Lemire algorithm (as in Go's strconv): the product with a 128-bit truncated
    power of ten. Returns (value, ok); not ok in the rare cases it cannot decide."""
    man = _U(mantissa)
    clz = _U(64 - bit_length(mantissa))
    man <<= clz
    exp2 = _U((217706 * exp10 >> 16) + 64 + 1023) - clz
    x_hi = mul_high(man, _POW10_128[exp10 + 22, 0])
    x_lo = man * _POW10_128[exp10 + 22, 0]
    if (x_hi & _U(0x1FF)) == _U(0x1FF) and x_lo + man < man:  # widen to 192 bits
        y_hi = mul_high(man, _POW10_128[exp10 + 22, 1])
        y_lo = man * _POW10_128[exp10 + 22, 1]
        merged_hi, merged_lo = x_hi, x_lo + y_hi
        if merged_lo < x_lo:
            merged_hi += _U(1)
        if (merged_hi & _U(0x1FF)) == _U(0x1FF) and merged_lo + _U(1) == _U(0) \
                and y_lo + man < man:
            return 0.0, False
        x_hi, x_lo = merged_hi, merged_lo
    msb = x_hi >> _U(63)
    mant = x_hi >> (msb + _U(9))
    exp2 -= _U(1) ^ msb
    if x_lo == _U(0) and (x_hi & _U(0x1FF)) == _U(0) and (mant & _U(3)) == _U(1):
        return 0.0, False  # halfway between two doubles
    mant += mant & _U(1)
    mant >>= _U(1)
    if (mant >> _U(53)) > _U(0):
        mant >>= _U(1)
        exp2 += _U(1)
    if exp2 - _U(1) >= _U(0x7FF - 1):  # subnormal or overflow
        return 0.0, False
    return bits_float((exp2 << _U(52)) | (mant & _U((1 << 52) - 1))), True


_INT_POW10 = np.array([10**k for k in range(9)], dtype=np.int64)


@nb.njit(cache=True, inline="always", _nrt=False)
def _digit_run(buf, i):
    """(count, value) of the up to 8 decimal digits starting at ``i`` (needs ``i + 8 <= n``).

    SWAR: a byte is a digit iff neither ``b - '0'`` nor ``b + 0x46`` sets its top bit; borrows
    and carries only move to later characters, so the first flagged byte is the first
    non-digit. The digits, shifted to the word's top, parse as one 8-digit number.
    """
    word = load64(buf, i)
    flags = ((word + _U(0x4646464646464646)) | (word - _U(0x3030303030303030))) \
        & _U(0x8080808080808080)
    count = count_trailing_zeros(flags) >> _U(3)
    if count == _U(0):
        return np.int64(0), np.int64(0)
    v = (word - _U(0x3030303030303030)) << (_U(64) - _U(8) * count)
    v = v * _U(10) + (v >> _U(8))
    v = ((v & _U(0x000000FF000000FF)) * _U(0x000F424000000064)
         + ((v >> _U(16)) & _U(0x000000FF000000FF)) * _U(0x0000271000000001)) >> _U(32)
    return np.int64(count), np.int64(v & _U(0xFFFFFFFF))


@nb.njit(cache=True, inline="always", _nrt=False)
def _number(buf, i):
    """Parse the JSON number at ``i``: (value, end, exact); not exact asks for float()."""
    n = buf.size
    negative = False
    if i < n and buf[i] == 45:
        negative = True
        i += 1
    c = _peek(buf, i)
    if c == 78 or c == 73:  # NaN, Infinity: Python's json accepts them
        raise ValueError("non-finite number")
    mantissa = 0
    digits = 0
    exp10 = 0
    dropped = False
    integral = True
    if c == 48:
        i += 1
    elif 49 <= c <= 57:
        while i < n and 48 <= buf[i] <= 57:
            if digits < 18:
                mantissa = mantissa * 10 + (buf[i] - 48)
                digits += 1
            else:
                dropped = True
                exp10 += 1
            i += 1
    else:
        raise ValueError("invalid number")
    if i < n and buf[i] == 46:
        integral = False
        i += 1
        if not (i < n and 48 <= buf[i] <= 57):
            raise ValueError("invalid number")
        # Long fractions (17-digit coordinates) 8 digits a word; short ones (AV2's cropped
        # maps write 2-4 decimals) cost less digit by digit.
        if digits > 0 and i + 8 <= n and 48 <= buf[i + 4] <= 57:
            while i + 8 <= n:
                count, value = _digit_run(buf, i)
                if digits + count > 18:
                    break
                mantissa = mantissa * _INT_POW10[count] + value
                digits += count
                exp10 -= count
                i += count
                if count < 8:
                    break
        while i < n and 48 <= buf[i] <= 57:
            d = buf[i] - 48
            if digits == 0 and d == 0:
                exp10 -= 1
            elif digits < 18:
                mantissa = mantissa * 10 + d
                digits += 1
                exp10 -= 1
            elif d != 0:
                dropped = True
            i += 1
    if i < n and (buf[i] == 101 or buf[i] == 69):
        integral = False
        i += 1
        sign = 1
        if i < n and (buf[i] == 43 or buf[i] == 45):
            sign = -1 if buf[i] == 45 else 1
            i += 1
        if not (i < n and 48 <= buf[i] <= 57):
            raise ValueError("invalid number")
        e = 0
        while i < n and 48 <= buf[i] <= 57:
            if e < 100000:
                e = e * 10 + (buf[i] - 48)
            i += 1
        exp10 += sign * e
    if mantissa == 0:  # json gives int 0 for "-0", float -0.0 for "-0.0"
        return (-0.0 if negative and not integral else 0.0), i, True
    if dropped or exp10 > 22 or exp10 < -22:
        return 0.0, i, False
    exact = True
    if mantissa > 2**53:  # 17-18 digits
        value, exact = _eisel_lemire(mantissa, exp10)
    elif exp10 >= 0:  # Clinger's fast path: both factors exact, one rounding
        value = float(mantissa) * _POW10[exp10]
    else:
        value = float(mantissa) / _POW10[-exp10]
    return (-value if negative else value), i, exact


@nb.njit(cache=True, inline="always", _nrt=False)
def _integer(buf, i):
    """Parse a JSON integer (an id) at ``i``: (value, end)."""
    negative = False
    if i < buf.size and buf[i] == 45:
        negative = True
        i += 1
    if not 48 <= _peek(buf, i) <= 57:
        raise ValueError("expected an integer")
    value = 0
    digits = 0
    while i < buf.size and 48 <= buf[i] <= 57:
        value = value * 10 + (buf[i] - 48)
        digits += 1
        i += 1
    if digits > 18:
        raise ValueError("integer too large")
    if i < buf.size and (buf[i] == 46 or buf[i] == 101 or buf[i] == 69):
        raise ValueError("expected an integer")
    return (-value if negative else value), i


@nb.njit(cache=True, inline="always", _nrt=False)
def _next(buf, i, close):
    """After an element: index past ``,`` (more: True) or past ``close`` (more: False)."""
    i = _ws(buf, i)
    c = _peek(buf, i)
    if c == 44:
        return i + 1, True
    if c == close:
        return i + 1, False
    raise ValueError("expected ',' or a closing bracket")


@nb.njit(cache=True, inline="always", _nrt=False)
def _opens(buf, i, char, close):
    """Index past the opening ``char`` at ``i`` and whether the container is empty."""
    i = _ws(buf, _expect(buf, i, char))
    if _peek(buf, i) == close:
        return i + 1, True
    return i, False


@nb.njit(cache=True, _nrt=False)
def _skip(buf, i, stack):
    """Validate and skip the JSON value at ``i``; returns the index past it."""
    depth = 0
    while True:
        i = _ws(buf, i)
        c = _peek(buf, i)
        if c == 123 or c == 91:
            close = 125 if c == 123 else 93
            j = _ws(buf, i + 1)
            if _peek(buf, j) == close:
                i = j + 1
            else:
                if depth == stack.size:
                    raise ValueError("nesting too deep")
                stack[depth] = c
                depth += 1
                i = j
                if c == 123:
                    _, _, i = _key(buf, i)
                continue
        elif c == 34:
            _, _, i = _string(buf, i)
        elif c == 116:
            i = _literal(buf, i, _TRUE)
        elif c == 102:
            i = _literal(buf, i, _FALSE)
        elif c == 110:
            i = _literal(buf, i, _NULL)
        else:
            _, i, _ = _number(buf, i)
        while depth > 0:  # a value ended: step to the next one or close containers
            i = _ws(buf, i)
            c = _peek(buf, i)
            top = stack[depth - 1]
            if c == 44:
                i += 1
                if top == 123:
                    _, _, i = _key(buf, i)
                break
            if (c == 125 and top == 123) or (c == 93 and top == 91):
                depth -= 1
                i += 1
            else:
                raise ValueError("expected ',' or a closing bracket")
        if depth == 0:
            return i


# ``{"x": ``, ``, "y": ``, ``, "z": `` as little-endian words: the point layout json.dumps writes.
_POINT_KEYS = np.array([int.from_bytes(key, "little") for key in (b'{"x": ', b', "y": ',
                                                                   b', "z": ')], dtype=np.uint64)
_POINT_KEY_MASKS = np.array([2**48 - 1, 2**56 - 1, 2**56 - 1], dtype=np.uint64)


@nb.njit(cache=True, inline="always", _nrt=False)
def _coordinate(buf, i, points, k, axis, fallback, counters):
    """Parse the number at ``i`` into ``points[k, axis]`` (its span into ``fallback`` if
    float() must parse it); returns the index past it."""
    value, end, exact = _number(buf, i)
    points[k, axis] = value
    if not exact:
        f = counters[_N_FALLBACK]
        fallback[f, 0] = 3 * k + axis
        fallback[f, 1] = i
        fallback[f, 2] = end
        counters[_N_FALLBACK] = f + 1
    return end


@nb.njit(cache=True, inline="always", _nrt=False)
def _canonical_point(buf, i, points, k, fallback, counters):
    """Parse the point at ``i`` into ``points[k]`` if it is laid out exactly as json.dumps
    writes it, comparing each key with one word; returns the index past it, or -1 having
    kept nothing (the general parser then reads it)."""
    fallbacks = counters[_N_FALLBACK]
    for axis in range(3):
        if i + 8 > buf.size or (load64(buf, i) & _POINT_KEY_MASKS[axis]) != _POINT_KEYS[axis]:
            counters[_N_FALLBACK] = fallbacks
            return -1
        i = _coordinate(buf, i + (6 if axis == 0 else 7), points, k, axis, fallback, counters)
    if i < buf.size and buf[i] == 125:
        return i + 1
    counters[_N_FALLBACK] = fallbacks
    return -1


@nb.njit(cache=True, _nrt=False)
def _points(buf, i, points, fallback, counters, stack):
    """Parse a list of {"x", "y", "z"} objects into ``points``: (first, count, end)."""
    first = counters[_N_POINTS]
    i, empty = _opens(buf, i, 91, 93)
    more = not empty
    while more:
        k = counters[_N_POINTS]
        if k == points.shape[0]:
            raise ValueError("too many points")
        i = _ws(buf, i)
        end = _canonical_point(buf, i, points, k, fallback, counters)
        if end >= 0:
            counters[_N_POINTS] = k + 1
            i, more = _next(buf, end, 93)
            continue
        i, empty = _opens(buf, i, 123, 125)
        seen = 0
        more_keys = not empty
        while more_keys:
            s, e, i = _key(buf, i)
            axis = int(buf[s]) - 120 if e - s == 1 else -1  # x, y, z
            i = _ws(buf, i)
            if 0 <= axis <= 2:
                i = _coordinate(buf, i, points, k, axis, fallback, counters)
                seen |= 1 << axis
            else:
                i = _skip(buf, i, stack)
            i, more_keys = _next(buf, i, 125)
        if seen != 7:
            raise ValueError("point without x, y and z")
        counters[_N_POINTS] = k + 1
        i, more = _next(buf, i, 93)
    return first, counters[_N_POINTS] - first, i


@nb.njit(cache=True, _nrt=False)
def _ids(buf, i, ids, counters):
    """Parse a list of integer ids into ``ids``: (first, count, end)."""
    first = counters[_N_IDS]
    i, empty = _opens(buf, i, 91, 93)
    more = not empty
    while more:
        k = counters[_N_IDS]
        if k == ids.size:
            raise ValueError("too many ids")
        ids[k], i = _integer(buf, _ws(buf, i))
        counters[_N_IDS] = k + 1
        i, more = _next(buf, i, 93)
    return first, counters[_N_IDS] - first, i


@nb.njit(cache=True, _nrt=False)
def _enum(buf, i, names, lengths, marks):
    s, e, i = _string(buf, _ws(buf, i))
    code = _lookup(buf, s, e, names, lengths)
    if code < 0:
        if marks:
            raise ValueError("unknown lane mark type")
        raise ValueError("unknown lane type")
    return code, i


@nb.njit(cache=True, _nrt=False)
def _lane(buf, i, row, points, fallback, ids, counters, stack):
    """Parse one lane segment object into ``row`` (a _LANE_COLUMNS table row)."""
    i, empty = _opens(buf, i, 123, 125)
    more = not empty
    row[:] = 0
    while more:
        s, e, i = _key(buf, i)
        key = _lookup(buf, s, e, _LANE_KEYS[0], _LANE_KEYS[1])
        i = _ws(buf, i)
        if key == _L_ID:
            row[_L_ID], i = _integer(buf, i)
        elif key == _L_TYPE:
            row[_L_TYPE], i = _enum(buf, i, _LANE_TYPES[0], _LANE_TYPES[1], False)
        elif key == _L_LEFT_MARK or key == _L_RIGHT_MARK:
            row[key], i = _enum(buf, i, _MARK_TYPES[0], _MARK_TYPES[1], True)
        elif key == _L_INTERSECTION:  # index into True, False, None
            c = _peek(buf, i)
            if c == 116:
                row[key], i = 0, _literal(buf, i, _TRUE)
            elif c == 102:
                row[key], i = 1, _literal(buf, i, _FALSE)
            else:
                row[key], i = 2, _literal(buf, i, _NULL)
        elif key == _L_LEFT_NB or key == _L_RIGHT_NB:
            present = key - _L_LEFT_NB + _L_LEFT_NB_SET
            if _peek(buf, i) == 110:
                row[key], row[present], i = 0, 0, _literal(buf, i, _NULL)
            else:
                row[key], i = _integer(buf, i)
                row[present] = 1
        elif key == _L_PRED or key == _L_SUCC:
            row[key], row[key - _L_PRED + _L_PRED_N], i = _ids(buf, i, ids, counters)
        elif key >= _L_LEFT:
            row[key], row[key - _L_LEFT + _L_LEFT_N], i = _points(
                buf, i, points, fallback, counters, stack)
        else:
            i = _skip(buf, i, stack)
        if key >= 0:
            row[_L_SEEN] |= 1 << key
        i, more = _next(buf, i, 125)
    if row[_L_SEEN] != (1 << 12) - 1:
        raise ValueError("lane segment without all of its keys")
    return i


@nb.njit(cache=True, _nrt=False)
def _crosswalk(buf, i, row, points, fallback, counters, stack):
    """Parse one pedestrian crossing object into ``row``."""
    i, empty = _opens(buf, i, 123, 125)
    more = not empty
    row[:] = 0
    while more:
        s, e, i = _key(buf, i)
        key = _lookup(buf, s, e, _CROSSWALK_KEYS[0], _CROSSWALK_KEYS[1])
        i = _ws(buf, i)
        if key == _C_ID:
            row[_C_ID], i = _integer(buf, i)
        elif key == _C_EDGE1 or key == _C_EDGE2:
            row[key], row[key + 2], i = _points(buf, i, points, fallback, counters, stack)
        else:
            i = _skip(buf, i, stack)
        if key >= 0:
            row[_C_SEEN] |= 1 << key
        i, more = _next(buf, i, 125)
    if row[_C_SEEN] != 7:
        raise ValueError("pedestrian crossing without id, edge1 and edge2")
    return i


def _scan_map(buf: np.ndarray) -> tuple:
    """Scan a whole map JSON document.

    Returns (points [K, 3] float64, fallback [F, 3] (flat point index, start, end) of numbers
    float() must parse, ids [I] int64, lanes [L, _LANE_COLUMNS] int64, crosswalks [C, 6]
    int64, which top-level keys were present (bit 0 lanes, bit 1 crossings)); raises
    ValueError(message) on invalid input.
    """
    n = buf.size
    points = np.empty((n // 16 + 1, 3), dtype=np.float64)  # a point takes >= 19 bytes
    fallback = np.empty((3 * points.shape[0], 3), dtype=np.int64)
    ids = np.empty(n // 2 + 1, dtype=np.int64)
    # Not zeroed: sized for the worst case, zeroing them cost ~0.1 ms (each row is, when used).
    lanes = np.empty((n // 128 + 1, _LANE_COLUMNS), dtype=np.int64)  # its keys take 191
    crosswalks = np.empty((n // 32 + 1, 6), dtype=np.int64)  # >= 35 bytes per crossing
    counters = np.zeros(5, dtype=np.int64)
    stack = np.empty(_MAX_DEPTH, dtype=np.uint8)
    top_seen = _scan_document(buf, points, fallback, ids, lanes, crosswalks, counters, stack)
    return (points[:counters[_N_POINTS]], fallback[:counters[_N_FALLBACK]],
            ids[:counters[_N_IDS]], lanes[:counters[_N_LANES]],
            crosswalks[:counters[_N_CROSSWALKS]], top_seen)


# Without the runtime (``_nrt=False``): every helper inlined into these loops took and dropped
# an atomic reference to ``buf`` (12 % of the scan). Hence the caller's arrays, and exception
# messages without the offending byte offset (``_read_map`` locates syntax errors instead).
@nb.njit(cache=True, _nrt=False)
def _scan_document(buf, points, fallback, ids, lanes, crosswalks, counters, stack):
    """The body of ``_scan_map``: fills the arrays, returns which top-level keys it saw."""
    n = buf.size
    top_seen = 0
    i, empty = _opens(buf, 0, 123, 125)
    more = not empty
    while more:
        s, e, i = _key(buf, i)
        key = _lookup(buf, s, e, _TOP_KEYS[0], _TOP_KEYS[1])
        if key < 0:
            i = _skip(buf, i, stack)
        else:
            top_seen |= 1 << key
            i, empty_group = _opens(buf, i, 123, 125)
            more_items = not empty_group
            while more_items:
                _, _, i = _key(buf, i)
                if key == 0:
                    k = counters[_N_LANES]
                    if k == lanes.shape[0]:
                        raise ValueError("too many lane segments")
                    i = _lane(buf, i, lanes[k], points, fallback, ids, counters, stack)
                    counters[_N_LANES] = k + 1
                else:
                    k = counters[_N_CROSSWALKS]
                    if k == crosswalks.shape[0]:
                        raise ValueError("too many pedestrian crossings")
                    i = _crosswalk(buf, i, crosswalks[k], points, fallback, counters, stack)
                    counters[_N_CROSSWALKS] = k + 1
                i, more_items = _next(buf, i, 125)
        i, more = _next(buf, i, 125)
    if _ws(buf, i) != n:
        raise ValueError("trailing data after the map object")
    return top_seen


class _Map(NamedTuple):
    """The lane and crosswalk sources of a record (its ``lane_*``/``crosswalk_*`` fields)."""

    lane_points: np.ndarray
    lane_counts: np.ndarray
    lane_type: np.ndarray
    lane_is_intersection: np.ndarray
    lane_mark_type: np.ndarray
    crosswalk_points: np.ndarray
    crosswalk_counts: np.ndarray
    topology_edge_index: np.ndarray
    topology_type: np.ndarray


_MAP_OK, _MAP_DUPLICATE_IDS, _MAP_NOT_FINITE, _MAP_BAD_LANE, _MAP_BAD_CROSSWALK = range(5)
_MAP_ERRORS = {
    _MAP_DUPLICATE_IDS: "map element ids are not unique",
    _MAP_NOT_FINITE: "NaN or infinite map coordinates",
    _MAP_BAD_LANE: "lane segment with an empty boundary or a one-point centerline",
    _MAP_BAD_CROSSWALK: "pedestrian crossing with an edge of fewer than two points",
}


def _syntax_error(raw: bytes) -> str:
    """Where the stdlib parser fails on ``raw`` (line, column, byte), or "" if it does not."""
    try:
        json.loads(raw)
    except (ValueError, RecursionError) as err:
        return f" ({err})"
    return ""


def _read_map(path: Path) -> tuple[dict, str]:
    """The map half of a record from ``log_map_archive_*.json``, and the file's fingerprint."""
    try:
        raw = path.read_bytes()
    except OSError as err:
        reason = "missing map JSON" if not path.exists() else f"unreadable map JSON ({err})"
        raise ScenarioError(path, reason) from err
    buf = np.frombuffer(raw, dtype=np.uint8)
    try:
        points, fallback, ids, lanes, crosswalks, top_seen = _scan_map(buf)
    except ValueError as err:
        raise ScenarioError(path, f"invalid map JSON: {err}{_syntax_error(raw)}") from err
    for index, start, end in fallback:
        points.flat[index] = float(raw[start:end])
    if not top_seen & 1 or lanes.shape[0] == 0:
        raise ScenarioError(path, "map has no lane segments")
    status, arrays = _arrange_map(points, ids, lanes, crosswalks)
    if status != _MAP_OK:
        raise ScenarioError(path, _MAP_ERRORS[status])
    return _Map(*arrays)._asdict(), fingerprint(raw)


@nb.njit(cache=True)
def _arrange_map(points, ids, lanes, crosswalks):
    """The record's map arrays from the scanner's tables, checked.

    Points become float32 (the reference's torch ``.float()`` of av2's float64 xyz), lane
    polylines are laid out left, right, centreline per lane, and the lane topology becomes
    edges neighbour -> lane in the reference's order: per lane its predecessors, successors
    (list order), left and right neighbour, dropping neighbours that are not in the map.
    Returns (status, arrays in _Map order).
    """
    num_lanes = lanes.shape[0]
    num_cw = crosswalks.shape[0]
    map_ids = np.concatenate((lanes[:, _L_ID], crosswalks[:, _C_ID]))
    order = np.argsort(map_ids, kind="mergesort")
    sorted_ids = map_ids[order]
    lane_counts = np.empty((num_lanes, 3), dtype=np.int32)
    cw_counts = np.empty((num_cw, 2), dtype=np.int32)
    num_edges = 0
    for i in range(num_lanes):
        for j in range(3):
            lane_counts[i, j] = lanes[i, _L_LEFT_N + j]
        num_edges += lanes[i, _L_PRED_N] + lanes[i, _L_SUCC_N] + 2
    for i in range(num_cw):
        cw_counts[i, 0] = crosswalks[i, _C_EDGE1_N]
        cw_counts[i, 1] = crosswalks[i, _C_EDGE2_N]
    lane_points = np.empty((lane_counts.sum(), 3), dtype=np.float32)
    cw_points = np.empty((cw_counts.sum(), 3), dtype=np.float32)
    edge_index = np.empty((2, num_edges), dtype=np.int64)
    edge_type = np.empty(num_edges, dtype=np.uint8)
    out = (lane_points, lane_counts, lanes[:, _L_TYPE].astype(np.uint8),
           lanes[:, _L_INTERSECTION].astype(np.uint8),
           lanes[:, _L_LEFT_MARK:_L_RIGHT_MARK + 1].astype(np.uint8), cw_points, cw_counts,
           edge_index[:, :0], edge_type[:0])
    for k in range(1, sorted_ids.size):
        if sorted_ids[k] == sorted_ids[k - 1]:
            return _MAP_DUPLICATE_IDS, out
    if (lane_counts[:, 2] < 2).any() or (lane_counts[:, :2] < 1).any():
        return _MAP_BAD_LANE, out
    if (cw_counts < 2).any():  # the reference's midline needs two (av2 returns 2-D for one)
        return _MAP_BAD_CROSSWALK, out

    n = 0
    for i in range(num_lanes):
        for j in range(3):
            start = lanes[i, _L_LEFT + j]
            for p in range(start, start + lane_counts[i, j]):
                for a in range(3):
                    lane_points[n, a] = np.float32(points[p, a])
                n += 1
    n = 0
    for i in range(num_cw):
        for j in range(2):
            start = crosswalks[i, _C_EDGE1 + j]
            for p in range(start, start + cw_counts[i, j]):
                for a in range(3):
                    cw_points[n, a] = np.float32(points[p, a])
                n += 1
    if not (np.isfinite(lane_points).all() and np.isfinite(cw_points).all()):
        return _MAP_NOT_FINITE, out

    e = 0
    for i in range(num_lanes):
        for kind in range(_PRED, _RIGHT_NEIGHBOUR + 1):
            if kind == _PRED or kind == _SUCC:
                column = _L_PRED if kind == _PRED else _L_SUCC
                first, count = lanes[i, column], lanes[i, column + _L_PRED_N - _L_PRED]
            else:
                column = _L_LEFT_NB if kind == _LEFT_NEIGHBOUR else _L_RIGHT_NB
                first, count = -1, lanes[i, column + _L_LEFT_NB_SET - _L_LEFT_NB]
            for q in range(count):
                neighbour = ids[first + q] if first >= 0 else lanes[i, column]
                slot = np.searchsorted(sorted_ids, neighbour)
                if slot < sorted_ids.size and sorted_ids[slot] == neighbour:
                    edge_index[0, e] = order[slot]
                    edge_index[1, e] = i
                    edge_type[e] = kind
                    e += 1
    return _MAP_OK, out[:7] + (edge_index[:, :e].copy(), edge_type[:e].copy())


# --------------------------------------------------------------------------------------------
# Map features, as the reference preprocessing computes them
# --------------------------------------------------------------------------------------------

# The reference computes angles with torch.atan2 on strided or 0-d float32 tensors, which
# torch evaluates element by element with libm's atan2f (not its SIMD kernel, and not a
# correctly rounded atan2: they differ in ~15% of the map's angles by one ulp). So call
# atan2f itself, through a ctypes pointer that no vectoriser can swap for another kernel.
_ATAN2F = ctypes.CDLL(ctypes.util.find_library("m")).atan2f
_ATAN2F.restype = ctypes.c_float
_ATAN2F.argtypes = [ctypes.c_float, ctypes.c_float]


@nb.njit  # not cached: numba cannot cache a ctypes pointer (compiles in ~0.2 s)
def _atan2f(y, x):
    out = np.empty(y.size, dtype=np.float32)
    for i in range(y.size):
        out[i] = _ATAN2F(y[i], x[i])
    return out


@intrinsic
def _fmaf(typingctx, a, b, c):
    """Fused multiply-add on float32 (one rounding)."""
    sig = nb.float32(nb.float32, nb.float32, nb.float32)

    def codegen(context, builder, signature, args):
        return builder.fma(*args)

    return sig, codegen


@nb.njit(cache=True)
def _norm_f32(v):
    """Row lengths of float32 vectors [n, d] as torch.norm's CPU kernel gets them.

    Its last-dimension loop accumulates ``acc += x * x`` in float32, which the compiler
    contracts into fused multiply-adds.
    """
    out = np.empty(v.shape[0], dtype=np.float32)
    for i in range(v.shape[0]):
        acc = v[i, 0] * v[i, 0]
        for j in range(1, v.shape[1]):
            acc = _fmaf(v[i, j], v[i, j], acc)
        out[i] = np.sqrt(acc)
    return out


def _angle(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """float32 ``atan2(y, x)`` as the reference computes it."""
    return _atan2f(np.ascontiguousarray(y, dtype=np.float32),
                   np.ascontiguousarray(x, dtype=np.float32))


@nb.njit(cache=True)
def _crosswalk_geometry(points, counts):
    """Per crosswalk: start and end [C, 3] (midpoints of the edges' first and last points),
    whether edge1 is the left boundary, the midline's point count, and whether the midline
    is the simple two-point case ``_assemble_map`` computes itself."""
    num = counts.shape[0]
    start = np.empty((num, 3), dtype=np.float32)
    end = np.empty((num, 3), dtype=np.float32)
    e1_left = np.empty(num, dtype=np.bool_)
    num_mid = np.empty(num, dtype=np.int64)
    simple = np.empty(num, dtype=np.bool_)
    o = 0
    two = np.float32(2)
    for c in range(num):
        n1, n2 = counts[c, 0], counts[c, 1]
        e1, e2 = points[o:o + n1], points[o + n1:o + n1 + n2]
        o += n1 + n2
        for a in range(3):
            start[c, a] = (e1[0, a] + e2[0, a]) / two
            end[c, a] = (e1[n1 - 1, a] + e2[n2 - 1, a]) / two
        # The side of edge1's midpoint relative to start -> end (float32, as the reference).
        qx = (e1[0, 0] + e1[n1 - 1, 0]) / two
        qy = (e1[0, 1] + e1[n1 - 1, 1]) / two
        fx, fy = end[c, 0] - start[c, 0], end[c, 1] - start[c, 1]
        e1_left[c] = fx * (qy - start[c, 1]) - fy * (qx - start[c, 0]) > 0
        span = _norm_f32(end[c:c + 1] - start[c:c + 1])[0]
        num_mid[c] = np.int64(np.ceil(np.float64(span) / 2.0)) + 1
        simple[c] = n1 == 2 and n2 == 2 and ((e1[0] != e1[1]).any() and (e2[0] != e2[1]).any())
    return start, end, e1_left, num_mid, simple


@nb.njit(cache=True)
def _midline(left, right, num, out):
    """av2 compute_midpoint_line for two-point edges, into ``out`` [num, 3] float32.

    interp_arc then reduces to ``p0 + (p1 - p0) * linspace(0, 1, num)`` in float64 with the
    float32 difference (the chord normalises to exactly 1); numpy's linspace is
    ``i * (1 / (num - 1))`` with the last value exactly 1.
    """
    step = 1.0 / (num - 1) if num > 1 else 0.0
    for i in range(num):
        s = 1.0 if i == num - 1 and num > 1 else i * step
        for a in range(3):
            lv = np.float64(left[0, a]) + np.float64(left[1, a] - left[0, a]) * s
            rv = np.float64(right[0, a]) + np.float64(right[1, a] - right[0, a]) * s
            out[i, a] = np.float32((lv + rv) / 2.0)


@nb.njit(cache=True)
def _vectors(line, forward, positions, vectors, n):
    """Append the vectors of a polyline (reversed unless ``forward``) from slot ``n``."""
    m = line.shape[0]
    for k in range(m - 1):
        i, j = (k, k + 1) if forward else (m - 1 - k, m - 2 - k)
        for a in range(3):
            positions[n, a] = line[i, a]
            vectors[n, a] = line[j, a] - line[i, a]
        n += 1
    return n


@nb.njit(cache=True)
def _assemble_map(lane_points, lane_counts, lane_marks, cw_points, cw_counts, start, end,
                  e1_left, num_mid, simple, given_mids, given_offsets):
    """Points and polygon vectors in the reference order (orientations come after).

    Polygons: lanes, crosswalks, reversed crosswalks. Points of a lane: left boundary, right
    boundary, centreline; of a crosswalk: left edge, right edge, midline; of its reversed
    twin: the reversed right edge, left edge and midline (whose vectors are exactly the
    negated reversed vectors, as a - b == -(b - a)). Midlines of non-simple crosswalks come
    precomputed in ``given_mids`` at ``given_offsets``.
    """
    num_lanes, num_cw = lane_counts.shape[0], cw_counts.shape[0]
    num_points = 0
    for i in range(num_lanes):
        num_points += lane_counts[i, 0] + lane_counts[i, 1] + lane_counts[i, 2] - 3
    for c in range(num_cw):
        num_points += 2 * (cw_counts[c, 0] + cw_counts[c, 1] + num_mid[c] - 3)
    positions = np.empty((num_points, 3), dtype=np.float32)
    vectors = np.empty((num_points, 3), dtype=np.float32)
    point_type = np.empty(num_points, dtype=np.uint8)
    point_side = np.empty(num_points, dtype=np.uint8)
    point_polygon = np.empty(num_points, dtype=np.int64)
    num_polygons = num_lanes + 2 * num_cw
    polygon_position = np.empty((num_polygons, 3), dtype=np.float32)
    polygon_vector = np.empty((num_polygons, 3), dtype=np.float32)

    n = 0
    o = 0
    for i in range(num_lanes):
        center = o + lane_counts[i, 0] + lane_counts[i, 1]
        for a in range(3):
            polygon_position[i, a] = lane_points[center, a]
            polygon_vector[i, a] = lane_points[center + 1, a] - lane_points[center, a]
        for j in range(3):
            line = lane_points[o:o + lane_counts[i, j]]
            o += lane_counts[i, j]
            first = n
            n = _vectors(line, True, positions, vectors, n)
            point_type[first:n] = lane_marks[i, j] if j < 2 else _CENTERLINE
            point_side[first:n] = j
            point_polygon[first:n] = i

    mid_offsets = np.zeros(num_cw + 1, dtype=np.int64)
    mid_offsets[1:] = np.cumsum(num_mid)
    mids = np.empty((mid_offsets[-1], 3), dtype=np.float32)
    cw_offsets = np.zeros(num_cw + 1, dtype=np.int64)
    for c in range(num_cw):
        cw_offsets[c + 1] = cw_offsets[c] + cw_counts[c, 0] + cw_counts[c, 1]
    for twin in range(2):  # all crosswalks, then all reversed twins
        for c in range(num_cw):
            o, n1, n2 = cw_offsets[c], cw_counts[c, 0], cw_counts[c, 1]
            e1, e2 = cw_points[o:o + n1], cw_points[o + n1:o + n1 + n2]
            left, right = (e1, e2) if e1_left[c] else (e2, e1)
            mid = mids[mid_offsets[c]:mid_offsets[c + 1]]
            if twin == 0:
                if simple[c]:
                    _midline(left, right, num_mid[c], mid)
                else:
                    mid[:] = given_mids[given_offsets[c]:given_offsets[c] + num_mid[c]]
            polygon = num_lanes + twin * num_cw + c
            for a in range(3):
                here, there = (start[c, a], end[c, a]) if twin == 0 else (end[c, a], start[c, a])
                polygon_position[polygon, a] = here
                polygon_vector[polygon, a] = there - here
            lines = (left, right, mid) if twin == 0 else (right, left, mid)
            for j in range(3):
                first = n
                n = _vectors(lines[j], twin == 0, positions, vectors, n)
                point_type[first:n] = _CENTERLINE if j == 2 else _CROSSWALK
                point_side[first:n] = j
                point_polygon[first:n] = polygon
    magnitude = _norm_f32(vectors[:, :2])
    return (positions, vectors, magnitude, point_type, point_side, point_polygon,
            polygon_position, polygon_vector)


def build_map_features(record: ScenarioRecord) -> dict[str, np.ndarray]:
    """The reference's map inputs from the record's lane and crosswalk polylines.

    Returns ``map_polygon__*`` [P], ``map_point__*`` [Q] and the two edge indices, keyed as in
    the parity features files. P = L + 2C polygons: lanes, crosswalks, reversed crosswalks.
    """
    cw_points, cw_counts = record.crosswalk_points, record.crosswalk_counts
    start, end, e1_left, num_mid, simple = _crosswalk_geometry(cw_points, cw_counts)
    # Midlines beyond the two-point case (none in AV2 maps) come from av2 itself.
    given = [np.zeros((0, 3), dtype=np.float32)]
    given_offsets = np.zeros(cw_counts.shape[0], dtype=np.int64)
    bounds = np.cumsum(cw_counts.ravel())
    for c in np.flatnonzero(~simple):
        edge1 = cw_points[bounds[2 * c] - cw_counts[c, 0]:bounds[2 * c]]
        edge2 = cw_points[bounds[2 * c]:bounds[2 * c + 1]]
        left, right = (edge1, edge2) if e1_left[c] else (edge2, edge1)
        given_offsets[c] = sum(len(g) for g in given)
        given.append(compute_midpoint_line(left, right, num_interp_pts=int(num_mid[c]))[0]
                     .astype(np.float32))
    (positions, vectors, magnitude, point_type, point_side, point_polygon, polygon_position,
     polygon_vector) = _assemble_map(
        record.lane_points, record.lane_counts, record.lane_mark_type, cw_points, cw_counts,
        start, end, e1_left, num_mid, simple, np.concatenate(given), given_offsets)

    num_lanes, num_cw = record.lane_counts.shape[0], cw_counts.shape[0]
    num_points = positions.shape[0]
    return {
        "map_polygon__num_nodes": np.array(num_lanes + 2 * num_cw),
        "map_polygon__position": polygon_position,
        "map_polygon__orientation": _angle(polygon_vector[:, 1], polygon_vector[:, 0]),
        "map_polygon__height": polygon_vector[:, 2].copy(),
        "map_polygon__type": np.concatenate([record.lane_type,
                                             np.full(2 * num_cw, _PEDESTRIAN, np.uint8)]),
        "map_polygon__is_intersection": np.concatenate([
            record.lane_is_intersection, np.full(2 * num_cw, _NO_INTERSECTION, np.uint8)]),
        "map_point__num_nodes": np.array(num_points),
        "map_point__position": positions,
        "map_point__orientation": _angle(vectors[:, 1], vectors[:, 0]),
        "map_point__magnitude": magnitude,
        "map_point__height": vectors[:, 2].copy(),
        "map_point__type": point_type,
        "map_point__side": point_side,
        "map_point__to__map_polygon__edge_index": np.stack([np.arange(num_points),
                                                             point_polygon]),
        "map_polygon__to__map_polygon__edge_index": record.topology_edge_index,
        "map_polygon__to__map_polygon__type": record.topology_type,
    }

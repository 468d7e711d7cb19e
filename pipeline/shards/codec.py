"""Compact, lossless binary encoding of a ScenarioRecord (one blob per scenario in a shard).

Layout: ``MAGIC, version (u8), raw size (u32)`` then one zstd frame holding ``header size
(u32), JSON header, streams``. The header has the scalars, the track ids and, per stream, its
name, transform, dtype and length. Every stream is an unsigned integer array stored as byte
planes (all first bytes, then all second bytes, ...), so that zstd's entropy coder sees the
mostly-zero high bytes of small residuals.

Float32 values are stored as integer residuals of their bit patterns (arithmetic modulo
2**32), so decoding is exact whatever the values:

- agent x, y, heading, velocity at the observed steps only, track by track in time order:
  second differences (``d2``) or first differences (``d1``) of the bit patterns, or for
  velocity the difference to the central-difference velocity of the decoded positions
  (``grad``: files made from positions by finite differences have exactly that), whichever
  is smaller;
- map polylines: integer centimetres or millimetres with first differences when every value
  round-trips through them (AV2 maps store decimals), else ``d2`` of the bit patterns.

Derived map features (orientations, magnitudes, crosswalk midlines) are not stored: the
decoded record recomputes them with the same code as ``load_scenario``.
"""

from __future__ import annotations

import json
import math
import struct

import numba as nb
import numpy as np
import pyarrow as pa
from av2.datasets.motion_forecasting.constants import AV2_SCENARIO_STEP_HZ

from pipeline.config import TOTAL_STEPS
from pipeline.shards.scenario import ScenarioRecord

MAGIC = b"TEsr"
VERSION = 1
_PREFIX = struct.Struct("<4sBI")
_U32 = struct.Struct("<I")
_ZSTD = pa.Codec("zstd", compression_level=1)  # level 3: ~1% smaller, twice the time
_DT = 1.0 / AV2_SCENARIO_STEP_HZ
_F32_MAX = float(np.finfo(np.float32).max)
_SCALES = np.array([100.0, 1000.0])  # centimetres, millimetres
_D1, _D2, _GRAD = 0, 1, 2  # float-stream transforms; quantised ones are "q<scale>"
_METHODS = ("d1", "d2", "grad")
_SCALAR_FIELDS = ("scenario_id", "city", "num_steps", "focal_index", "av_index")


class CodecError(ValueError):
    """A blob that is not an encoded ScenarioRecord of this version."""


# --------------------------------------------------------------------------------------------
# Integer transforms (numba). Arithmetic is modulo 2**32: numba widens uint32 operations to
# 64 bits, so every result is cast back explicitly.
# --------------------------------------------------------------------------------------------

@nb.njit(cache=True, inline="always")
def _zigzag(r):
    r = np.uint32(r)
    return np.uint32((r << np.uint32(1)) ^ np.uint32(np.uint32(0) - (r >> np.uint32(31))))


@nb.njit(cache=True, inline="always")
def _unzigzag(z):
    z = np.uint32(z)
    return np.uint32((z >> np.uint32(1)) ^ np.uint32(np.uint32(0) - (z & np.uint32(1))))


@nb.njit(cache=True)
def _differences(u, order):
    """Zigzagged ``order``-th differences (1 or 2) of a uint32 sequence."""
    out = np.empty(u.size, dtype=np.uint32)
    prev = np.uint32(0)
    step = np.uint32(0)
    for i in range(u.size):
        d = np.uint32(u[i] - prev)
        out[i] = _zigzag(np.uint32(d - step) if order == 2 else d)
        step = d
        prev = np.uint32(u[i])
    return out


@nb.njit(cache=True)
def _sums(z, order):
    """Inverse of ``_differences``."""
    out = np.empty(z.size, dtype=np.uint32)
    value = np.uint32(0)
    step = np.uint32(0)
    for i in range(z.size):
        r = _unzigzag(z[i])
        step = np.uint32(step + r) if order == 2 else r
        value = np.uint32(value + step)
        out[i] = value
    return out


@nb.njit(cache=True)
def _bit_cost(z):
    """Approximate coded size in byte planes: how many bytes above the lowest are nonzero."""
    total = 0
    for v in z:
        total += (v > 0xFF) + (v > 0xFFFF) + (v > 0xFFFFFF)
    return total


@nb.njit(cache=True)
def _gradient(x, first, last):
    """Central-difference velocity (one-sided at track ends, 0 for single steps) of the
    ragged float32 positions ``x``, as float32 bit patterns: a predictor, so only its
    determinism matters (clipped: no inf or NaN whose bits could vary by platform)."""
    out = np.empty(x.size, dtype=np.float32)
    for i in range(x.size):
        ahead = np.float64(x[i]) if last[i] else np.float64(x[i + 1])
        behind = np.float64(x[i]) if first[i] else np.float64(x[i - 1])
        if first[i] and last[i]:
            grad = 0.0
        elif first[i] or last[i]:
            grad = (ahead - behind) / _DT
        else:
            grad = (ahead - behind) / (2 * _DT)
        out[i] = min(max(grad, -_F32_MAX), _F32_MAX)
    return out.view(np.uint32)


@nb.njit(cache=True)
def _ragged(observed, bits):
    """``bits[observed]`` for the [N, S, C] bit patterns of a per-step array: [C, R]."""
    count = observed.sum()
    flat = bits.reshape(observed.size, bits.shape[2])
    mask = observed.ravel()
    out = np.empty((flat.shape[1], count), dtype=np.uint32)
    n = 0
    for i in range(mask.size):
        if mask[i]:
            for j in range(flat.shape[1]):
                out[j, n] = flat[i, j]
            n += 1
    return out


@nb.njit(cache=True)
def _track_ends(observed):
    """Flags of each track's first and last observed step in the ragged sequence."""
    count = observed.sum()
    first = np.zeros(count, dtype=np.bool_)
    last = np.zeros(count, dtype=np.bool_)
    n = 0
    for k in range(observed.shape[0]):
        m = observed[k].sum()
        if m:
            first[n] = True
            last[n + m - 1] = True
            n += m
    return first, last


@nb.njit(cache=True)
def _encode_agents(observed, position, velocity, heading):
    """Residual streams [5, R] (x, y, heading, vx, vy) and their transforms [5], from the
    bit patterns of the record's arrays (position, velocity [N, S, 2], heading [N, S, 1])."""
    first, last = _track_ends(observed)
    pos = _ragged(observed, position)
    vel = _ragged(observed, velocity)
    head = _ragged(observed, heading)[0]
    streams = np.empty((5, head.size), dtype=np.uint32)
    methods = np.empty(5, dtype=np.int64)
    for axis in range(2):
        x = pos[axis]
        streams[axis] = _differences(x, 2)
        methods[axis] = _D2
        v = vel[axis]
        by_diff = _differences(v, 2)
        grad = _gradient(x.view(np.float32), first, last)
        by_grad = np.empty_like(v)
        for i in range(v.size):
            by_grad[i] = _zigzag(np.uint32(v[i] - grad[i]))
        use_grad = _bit_cost(by_grad) < _bit_cost(by_diff)
        streams[3 + axis] = by_grad if use_grad else by_diff
        methods[3 + axis] = _GRAD if use_grad else _D2
    d1 = _differences(head, 1)
    d2 = _differences(head, 2)
    use_d1 = _bit_cost(d1) <= _bit_cost(d2)
    streams[2] = d1 if use_d1 else d2
    methods[2] = _D1 if use_d1 else _D2
    return streams, methods


@nb.njit(cache=True)
def _decode_agents(observed, streams, methods):
    """Inverse of ``_encode_agents``: position [N, S, 2], velocity [N, S, 2], heading [N, S]."""
    num_tracks, steps = observed.shape
    first, last = _track_ends(observed)
    values = np.empty((5, streams.shape[1]), dtype=np.uint32)
    for s in (0, 1, 2, 3, 4):  # positions before the velocities predicted from them
        if methods[s] == _GRAD:
            grad = _gradient(values[s - 3].view(np.float32), first, last)
            for i in range(grad.size):
                values[s, i] = np.uint32(grad[i] + _unzigzag(streams[s, i]))
        else:
            values[s] = _sums(streams[s], 1 if methods[s] == _D1 else 2)
    floats = values.view(np.float32)
    position = np.zeros((num_tracks, steps, 2), dtype=np.float32)
    velocity = np.zeros((num_tracks, steps, 2), dtype=np.float32)
    heading = np.zeros((num_tracks, steps), dtype=np.float32)
    n = 0
    for k in range(num_tracks):
        for t in range(steps):
            if observed[k, t]:
                position[k, t, 0] = floats[0, n]
                position[k, t, 1] = floats[1, n]
                heading[k, t] = floats[2, n]
                velocity[k, t, 0] = floats[3, n]
                velocity[k, t, 1] = floats[4, n]
                n += 1
    return position, velocity, heading


@nb.njit(cache=True)
def _encode_coordinates(values, scales):
    """(method, stream) of one coordinate of a polyline set: index of the first scale at
    which every value is an exact integer (first differences of those), else -1 (``d2`` of
    the bit patterns)."""
    k = np.empty(values.size, dtype=np.int64)
    for s in range(scales.size):
        scale = scales[s]
        exact = True
        for i in range(values.size):
            q = np.rint(np.float64(values[i]) * scale)
            # -0.0 == 0.0, but an integer cannot carry the sign: treat it as not exact.
            if abs(q) >= 2.0**31 or np.float32(q / scale) != values[i] or (
                    values[i] == 0 and math.copysign(1.0, values[i]) < 0):
                exact = False
                break
            k[i] = np.int64(q)
        if exact:
            return s, _differences(k.astype(np.uint32), 1)
    return -1, _differences(values.view(np.uint32), 2)


@nb.njit(cache=True)
def _decode_coordinates(method, z, scales):
    if method < 0:
        return _sums(z, 2).view(np.float32)
    k = _sums(z, 1).view(np.int32)
    out = np.empty(z.size, dtype=np.float32)
    for i in range(z.size):
        out[i] = np.float32(np.float64(k[i]) / scales[method])
    return out


@nb.njit(cache=True)
def _encode_polylines(points, on_center, scales):
    """Coordinate streams of a flat polyline array [K, 3]: for the edge points, then the
    centreline points, the x, y, z streams concatenated, with their methods and sizes [6]."""
    methods = np.empty(6, dtype=np.int64)
    sizes = np.empty(6, dtype=np.int64)
    out = np.empty(points.size, dtype=np.uint32)
    n = 0
    for part in range(2):
        mask = on_center if part else ~on_center
        selected = points[mask]
        for axis in range(3):
            values = np.ascontiguousarray(selected[:, axis])
            method, z = _encode_coordinates(values, scales)
            methods[3 * part + axis] = method
            sizes[3 * part + axis] = z.size
            out[n:n + z.size] = z
            n += z.size
    return out, methods, sizes


@nb.njit(cache=True)
def _decode_polylines(z, methods, sizes, on_center, scales):
    points = np.empty((on_center.size, 3), dtype=np.float32)
    n = 0
    for part in range(2):
        rows = np.flatnonzero(on_center if part else ~on_center)
        for axis in range(3):
            k = 3 * part + axis
            values = _decode_coordinates(methods[k], z[n:n + sizes[k]], scales)
            n += sizes[k]
            for i in range(rows.size):
                points[rows[i], axis] = values[i]
    return points


def _narrow(values: np.ndarray) -> np.ndarray:
    """Non-negative integers in the narrowest unsigned dtype."""
    top = int(values.max(initial=0))
    dtype = np.uint8 if top < 2**8 else np.uint16 if top < 2**16 else np.uint32
    return values.astype(dtype)


def _planes(values: np.ndarray) -> bytes:
    values = np.ascontiguousarray(values)
    if values.itemsize == 1:
        return values.tobytes()
    return values.view(np.uint8).reshape(-1, values.itemsize).T.tobytes()


def _unplanes(raw: memoryview, dtype: np.dtype, count: int) -> np.ndarray:
    planes = np.frombuffer(raw, dtype=np.uint8).reshape(dtype.itemsize, count)
    out = np.empty((count, dtype.itemsize), dtype=np.uint8)
    for byte in range(dtype.itemsize):
        out[:, byte] = planes[byte]
    return out.view(dtype).ravel()


def _roles(counts: np.ndarray, center_column: int | None) -> np.ndarray:
    """Per point of a flat polyline array: whether it lies on a centreline."""
    role = np.zeros(counts.shape, dtype=bool)
    if center_column is not None:
        role[:, center_column] = True
    return np.repeat(role.ravel(), counts.ravel().astype(np.int64))


_POLYLINES = (("lane", 3, 2), ("crosswalk", 2, None))  # group, columns, centreline column


# --------------------------------------------------------------------------------------------
# Record <-> blob
# --------------------------------------------------------------------------------------------

def encode_record(record: ScenarioRecord) -> bytes:
    """Serialise ``record`` losslessly (float32 values bit-exact)."""
    streams: list[tuple[str, str, np.ndarray]] = []  # name, transform, unsigned ints

    observed = np.ascontiguousarray(record.observed)
    agents, methods = _encode_agents(
        observed, *(np.ascontiguousarray(a, dtype=np.float32).view(np.uint32) for a in (
            record.position, record.velocity, record.heading[..., None])))
    streams += [("track_type", "raw", record.track_type),
                ("track_category", "raw", record.track_category),
                ("observed", "raw", np.packbits(observed))]
    streams += [(name, _METHODS[m], agents[i])
                for i, (name, m) in enumerate(zip(("x", "y", "heading", "vx", "vy"), methods,
                                                  strict=True))]
    methods_of = {}
    for group, _, center in _POLYLINES:
        counts = getattr(record, f"{group}_counts")
        z, methods, sizes = _encode_polylines(
            np.ascontiguousarray(getattr(record, f"{group}_points")), _roles(counts, center),
            _SCALES)
        methods_of[group] = [methods.tolist(), sizes.tolist()]
        streams += [(f"{group}_points", "coordinates", z),
                    (f"{group}_counts", "raw", _narrow(counts.ravel()))]
    src, dst = record.topology_edge_index.astype(np.uint32)
    streams += [("lane_type", "raw", record.lane_type),
                ("lane_is_intersection", "raw", record.lane_is_intersection),
                ("lane_mark_type", "raw", record.lane_mark_type.ravel()),
                ("topology_dst", "d1", _narrow(_differences(dst, 1))),  # lane-major: small
                ("topology_src", "raw", _narrow(_differences(src - dst, 1))),
                ("topology_type", "raw", record.topology_type)]

    header = {name: getattr(record, name) for name in _SCALAR_FIELDS}
    header["track_id"] = record.track_id.tolist()
    header["lanes"] = int(record.lane_counts.shape[0])
    header["crosswalks"] = int(record.crosswalk_counts.shape[0])
    header["polylines"] = methods_of
    header["streams"] = [[name, method, values.dtype.str, int(values.size)]
                         for name, method, values in streams]
    head = json.dumps(header, separators=(",", ":")).encode()
    raw = b"".join([_U32.pack(len(head)), head] + [_planes(v) for _, _, v in streams])
    return _PREFIX.pack(MAGIC, VERSION, len(raw)) + _ZSTD.compress(raw, asbytes=True)


def decode_record(blob: bytes | bytearray | memoryview | pa.Buffer) -> ScenarioRecord:
    """Inverse of ``encode_record``; raises CodecError on a blob it did not write."""
    view = memoryview(blob)
    if len(view) < _PREFIX.size:
        raise CodecError("blob too short")
    magic, version, raw_size = _PREFIX.unpack_from(view)
    if magic != MAGIC or version != VERSION:
        raise CodecError(f"not a version-{VERSION} scenario record (magic {magic!r}, "
                         f"version {version})")
    try:
        raw = memoryview(_ZSTD.decompress(view[_PREFIX.size:], decompressed_size=raw_size,
                                          asbytes=True))
        (head_size,) = _U32.unpack_from(raw)
        offset = _U32.size + head_size
        header = json.loads(bytes(raw[_U32.size:offset]))
    except (OSError, ValueError, struct.error) as err:
        raise CodecError(f"corrupt scenario record ({err})") from err
    streams: dict[str, tuple[str, np.ndarray]] = {}
    for name, method, dtype, count in header["streams"]:
        dtype = np.dtype(dtype)
        size = dtype.itemsize * count
        streams[name] = (method, _unplanes(raw[offset:offset + size], dtype, count))
        offset += size
    if offset != len(raw):
        raise CodecError("corrupt scenario record (stream sizes do not add up)")

    def stream(name: str) -> np.ndarray:
        return streams[name][1]

    num_tracks = len(header["track_id"])
    observed = np.unpackbits(stream("observed"), count=num_tracks * TOTAL_STEPS)
    observed = observed.reshape(num_tracks, TOTAL_STEPS).view(bool)
    names = ("x", "y", "heading", "vx", "vy")
    agents = np.stack([stream(n) for n in names]) if num_tracks else np.zeros((5, 0), np.uint32)
    methods = np.array([_METHODS.index(streams[n][0]) for n in names])
    position, velocity, heading = _decode_agents(observed, agents, methods)

    polylines = {}
    for group, columns, center in _POLYLINES:
        rows = header["lanes" if group == "lane" else "crosswalks"]
        counts = stream(f"{group}_counts").astype(np.int32).reshape(rows, columns)
        methods, sizes = (np.array(v, dtype=np.int64) for v in header["polylines"][group])
        points = _decode_polylines(stream(f"{group}_points"), methods, sizes,
                                   _roles(counts, center), _SCALES)
        polylines[group] = (points, counts)

    dst = _sums(stream("topology_dst").astype(np.uint32), 1)
    src = dst + _sums(stream("topology_src").astype(np.uint32), 1)
    return ScenarioRecord(
        **{name: header[name] for name in _SCALAR_FIELDS},
        track_id=np.asarray(header["track_id"], dtype=str),
        track_type=stream("track_type"),
        track_category=stream("track_category"),
        observed=observed,
        position=position,
        heading=heading,
        velocity=velocity,
        lane_points=polylines["lane"][0],
        lane_counts=polylines["lane"][1],
        lane_type=stream("lane_type"),
        lane_is_intersection=stream("lane_is_intersection"),
        lane_mark_type=stream("lane_mark_type").reshape(-1, 2),
        crosswalk_points=polylines["crosswalk"][0],
        crosswalk_counts=polylines["crosswalk"][1],
        topology_edge_index=np.stack([src, dst]).view(np.int32).astype(np.int64),
        topology_type=stream("topology_type"),
    )

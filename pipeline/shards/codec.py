"""Compact, lossless binary encoding of a ScenarioRecord.

A record is two parts, so that a shard can store a map shared by several scenarios once:
the *scene* (scalars, tracks, the per-step agent arrays) and the *map* (polylines, lane
attributes, topology). Each part is ``magic, version (u8), frame size, frame content size,
crc32 of the raw bits (u32 each)``, one zstd frame (JSON header, byte arrays, tokens), then
the raw bits. A whole record is ``MAGIC, version, scene size (u32)``, scene part, map part.

Integer streams (every residual below, counts, indices) are hybrid integers: one token per
value (values below 4 themselves, else the bit length and the bit below the leading one),
stored as the difference to the previous token (a peaked distribution for zstd's entropy
coder), and the remaining low bits, packed in the raw section: zstd cannot shrink those.

Float32 values are stored as integer residuals of their bit patterns (modulo 2**32), so
decoding is exact whatever the values:

- agent x, y, heading, velocity at the observed steps, per track and array the smallest of:
  first, second or third differences, or for velocity the difference to the
  central-difference velocity of the decoded positions (files made from positions by finite
  differences have nearly that);
- map polylines, per axis: integer centimetres or millimetres when every value round-trips
  through them (AV2 maps store decimals), else bit patterns. Lane boundaries and crosswalk
  edges: an endpoint equal to an earlier polyline's endpoint as a reference to it (lanes
  share boundaries and meet end to start), the other points by first (integers) or second
  (bit patterns) differences along the polyline. Lane centrelines by differences too, or as
  the difference to the midline av2's ``compute_midpoint_line`` gets from the two boundaries
  (how AV2 made them: zero residuals on its maps), whichever is smaller.

Derived map features (orientations, magnitudes, crosswalk midlines) are not stored: the
decoded record recomputes them with the same code as ``load_scenario``. Predictors are
computed with explicit IEEE operations in numba, so that encoder and decoder agree bit for
bit on any machine; a non-finite prediction is replaced by zero for the same reason.
"""

from __future__ import annotations

import json
import math
import struct
import zlib

import numba as nb
import numpy as np
import pyarrow as pa
from av2.datasets.motion_forecasting.constants import AV2_SCENARIO_STEP_HZ

from pipeline.config import TOTAL_STEPS
from pipeline.shards.scenario import ScenarioRecord
from pipeline.shards.words import bit_length, store64

MAGIC = b"TEsr"
SCENE_MAGIC = b"TEsc"
MAP_MAGIC = b"TEmp"
VERSION = 2
_RECORD = struct.Struct("<4sBI")
_PART = struct.Struct("<4sBIII")
_U32 = struct.Struct("<I")
_ZSTD = pa.Codec("zstd", compression_level=1)  # level 3: ~1% smaller, twice the time
_DT = 1.0 / AV2_SCENARIO_STEP_HZ
_F32_MAX = float(np.finfo(np.float32).max)
_MASK = 0xFFFFFFFF
_SCALES = np.array([100.0, 1000.0])  # centimetres, millimetres
_D1, _D2, _D3, _GRAD = 0, 1, 2, 3  # per-track agent predictors
_SCALAR_FIELDS = ("scenario_id", "city", "num_steps", "focal_index", "av_index")
_AV = "AV"
_GROUPS = (("lane", True), ("crosswalk", False))  # polyline groups: with a centreline?
_HEX_DIGITS = np.frombuffer(b"0123456789abcdef", dtype=np.uint8)
_UUID_DASHES = np.array([8, 13, 18, 23])
_UUID_HEX = np.array([i for i in range(36) if i not in _UUID_DASHES])  # digit positions


class CodecError(ValueError):
    """A blob that is not an encoded ScenarioRecord of this version."""


# --------------------------------------------------------------------------------------------
# Integer kernels (numba). Bit patterns and residuals are int64 holding 0 .. 2**32 - 1:
# numba promotes mixed unsigned/signed arithmetic to float, int64 alone stays exact.
# --------------------------------------------------------------------------------------------

@nb.njit(cache=True, inline="always")
def _zigzag(r):
    """A residual modulo 2**32 as 0, 1, 2, ... for 0, -1, 1, ... (read as int32)."""
    signed = (r << 32) >> 32  # the low 32 bits, sign-extended
    return (signed << 1) ^ (signed >> 63)


@nb.njit(cache=True, inline="always")
def _unzigzag(z):
    """Inverse of ``_zigzag``, modulo 2**32."""
    return ((z >> 1) ^ -(z & 1)) & _MASK


@nb.njit(cache=True)
def _differences(u, order):
    """Zigzagged ``order``-th differences (1 or 2) of a sequence of values < 2**32."""
    out = np.empty(u.size, dtype=np.int64)
    prev = 0
    step = 0
    for i in range(u.size):
        d = (u[i] - prev) & _MASK
        out[i] = _zigzag(d - step if order == 2 else d)
        step = d
        prev = u[i]
    return out


@nb.njit(cache=True)
def _sums(z, order):
    """Inverse of ``_differences``."""
    out = np.empty(z.size, dtype=np.int64)
    value = 0
    step = 0
    for i in range(z.size):
        r = _unzigzag(z[i])
        step = (step + r) & _MASK if order == 2 else r
        value = (value + step) & _MASK
        out[i] = value
    return out


@nb.njit(cache=True)
def _bit_cost(z):
    """Approximate coded size of a residual stream: the sum of its bit lengths."""
    total = 0
    for v in z:
        total += bit_length(v)
    return total


@nb.njit(cache=True)
def _tokenize(z):
    """Hybrid-integer tokens (delta-coded, uint8) and packed low bits of values < 2**32."""
    n = z.size
    tokens = np.empty(n, dtype=np.uint8)
    # Not zeroed: every byte before the final position is written whole (8-byte stores).
    raw = np.empty(4 * n + 8, dtype=np.uint8)  # at most 30 bits a value, plus a word
    acc = 0  # bits not yet written whole: fewer than 8
    held = 0
    pos = 0
    prev = 0
    for i in range(n):
        v = z[i]
        token = v
        if v >= 4:
            k = bit_length(v)
            e = k - 2
            token = 4 + 2 * (k - 3) + ((v >> e) & 1)
            acc |= (v & ((1 << e) - 1)) << held
            held += e
            # Store a word whatever the count of whole bytes (no data-dependent branch).
            store64(raw, pos, np.uint64(acc))
            whole = held >> 3
            pos += whole
            acc >>= 8 * whole
            held &= 7
        tokens[i] = (token - prev) & 0xFF
        prev = token
    if held:
        raw[pos] = acc
        pos += 1
    return tokens, raw[:pos]


@nb.njit(cache=True)
def _untokenize(tokens, raw, pos, out):
    """Inverse of ``_tokenize`` into ``out``, reading the low bits from ``raw[pos:]``: (end of
    the bits, ok); not ok for a token no encoder writes or bits past the end."""
    bit = 8 * pos
    end = 8 * raw.size
    prev = 0
    for i in range(tokens.size):
        token = (np.int64(tokens[i]) + prev) & 0xFF
        prev = token
        out[i] = token
        if token >= 4:
            e = (token - 2) >> 1
            if token > 63 or bit + e > end:
                return pos, False
            # Up to 30 bits at any bit offset lie in 5 bytes (fewer at the end of ``raw``).
            b = bit >> 3
            if b + 5 <= raw.size:
                word = (np.int64(raw[b]) | np.int64(raw[b + 1]) << 8 | np.int64(raw[b + 2]) << 16
                        | np.int64(raw[b + 3]) << 24 | np.int64(raw[b + 4]) << 32)
            else:
                word = 0
                for j in range(raw.size - b):
                    word |= np.int64(raw[b + j]) << (8 * j)
            out[i] = ((2 | (token & 1)) << e) | ((word >> (bit & 7)) & ((1 << e) - 1))
            bit += e
    return (bit + 7) >> 3, True


# --------------------------------------------------------------------------------------------
# Agents
# --------------------------------------------------------------------------------------------

@nb.njit(cache=True)
def _gradient(x, first, last):
    """Central-difference velocity (one-sided at track ends, 0 for single steps) of the
    ragged float32 positions ``x``, as bit patterns: a predictor, so only its determinism
    matters (clipped: no inf or NaN whose bits could vary by platform)."""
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
    return out.view(np.uint32).astype(np.int64)


@nb.njit(cache=True)
def _ragged(observed, position, velocity, heading):
    """The bit patterns at the observed steps, track by track: x, y, heading, vx, vy [5, R]
    (position, velocity [N, S, 2], heading [N, S, 1])."""
    values = np.empty((5, observed.sum()), dtype=np.int64)
    n = 0
    for k in range(observed.shape[0]):
        for t in range(observed.shape[1]):
            if observed[k, t]:
                values[0, n] = position[k, t, 0]
                values[1, n] = position[k, t, 1]
                values[2, n] = heading[k, t, 0]
                values[3, n] = velocity[k, t, 0]
                values[4, n] = velocity[k, t, 1]
                n += 1
    return values


@nb.njit(cache=True)
def _track_layout(observed):
    """Offsets [N + 1] of each track's steps in the ragged sequence, and flags of each
    track's first and last observed step there."""
    count = observed.sum()
    bounds = np.zeros(observed.shape[0] + 1, dtype=np.int64)
    first = np.zeros(count, dtype=np.bool_)
    last = np.zeros(count, dtype=np.bool_)
    for k in range(observed.shape[0]):
        m = observed[k].sum()
        bounds[k + 1] = bounds[k] + m
        if m:
            first[bounds[k]] = True
            last[bounds[k + 1] - 1] = True
    return bounds, first, last


@nb.njit(cache=True, inline="always")
def _prediction(u, i, start, order, start_value):
    """``u[i]`` predicted by differences of ``order`` over the track that begins at ``start``
    (lower orders near its start; the previous track's first value for its first)."""
    k = i - start
    if k == 0:
        return start_value
    order = min(order, k)
    if order == 1:
        return u[i - 1]
    if order == 2:
        return 2 * u[i - 1] - u[i - 2]
    return 3 * (u[i - 1] - u[i - 2]) + u[i - 3]


@nb.njit(cache=True)
def _encode_tracks(u, bounds, grad, z, methods):
    """Residuals ``z`` of the ragged bit patterns ``u``, each track by its cheapest predictor
    (``methods``): differences of order 1 to 3, or ``grad`` if not empty."""
    start_value = 0
    for k in range(bounds.size - 1):
        a, b = bounds[k], bounds[k + 1]
        if a == b:
            continue
        head = min(b, a + 3)
        c1 = c2 = c3 = 0
        for i in range(a, head):
            c1 += bit_length(_zigzag(u[i] - _prediction(u, i, a, 1, start_value)))
            c2 += bit_length(_zigzag(u[i] - _prediction(u, i, a, 2, start_value)))
            c3 += bit_length(_zigzag(u[i] - _prediction(u, i, a, 3, start_value)))
        for i in range(head, b):  # the bulk, branch-free
            d1 = u[i] - u[i - 1]
            e1 = u[i - 1] - u[i - 2]
            c1 += bit_length(_zigzag(d1))
            c2 += bit_length(_zigzag(d1 - e1))
            c3 += bit_length(_zigzag(d1 - 2 * e1 + u[i - 2] - u[i - 3]))
        best, cost = _D1, c1
        if c2 < cost:
            best, cost = _D2, c2
        if c3 < cost:
            best, cost = _D3, c3
        if grad.size:
            cg = 0
            for i in range(a, b):
                cg += bit_length(_zigzag(u[i] - grad[i]))
            if cg < cost:
                best = _GRAD
        methods[k] = best
        if best == _GRAD:
            for i in range(a, b):
                z[i] = _zigzag(u[i] - grad[i])
        else:
            for i in range(a, head):
                z[i] = _zigzag(u[i] - _prediction(u, i, a, best + 1, start_value))
            if best == _D1:  # the bulk, one loop per predictor
                for i in range(head, b):
                    z[i] = _zigzag(u[i] - u[i - 1])
            elif best == _D2:
                for i in range(head, b):
                    z[i] = _zigzag(u[i] - 2 * u[i - 1] + u[i - 2])
            else:
                for i in range(head, b):
                    z[i] = _zigzag(u[i] - 3 * (u[i - 1] - u[i - 2]) - u[i - 3])
        start_value = u[a]


@nb.njit(cache=True)
def _decode_tracks(z, bounds, grad, methods, u):
    """Inverse of ``_encode_tracks``, into ``u``."""
    start_value = 0
    for k in range(bounds.size - 1):
        a, b = bounds[k], bounds[k + 1]
        if a == b:
            continue
        m = methods[k]
        if m == _GRAD:
            for i in range(a, b):
                u[i] = (grad[i] + _unzigzag(z[i])) & _MASK
        else:
            head = min(b, a + 3)
            for i in range(a, head):
                u[i] = (_prediction(u, i, a, m + 1, start_value) + _unzigzag(z[i])) & _MASK
            if m == _D1:  # the bulk, one loop per predictor
                for i in range(head, b):
                    u[i] = (u[i - 1] + _unzigzag(z[i])) & _MASK
            elif m == _D2:
                for i in range(head, b):
                    u[i] = (2 * u[i - 1] - u[i - 2] + _unzigzag(z[i])) & _MASK
            else:
                for i in range(head, b):
                    u[i] = (3 * (u[i - 1] - u[i - 2]) + u[i - 3] + _unzigzag(z[i])) & _MASK
        start_value = u[a]


@nb.njit(cache=True)
def _encode_agents(observed, position, velocity, heading):
    """Residual streams [5, R] (x, y, heading, vx, vy) and per-track predictors [5, N] from
    the bit patterns of the record's arrays (position, velocity [N, S, 2], heading [N, S, 1])."""
    bounds, first, last = _track_layout(observed)
    values = _ragged(observed, position, velocity, heading)
    z = np.empty(values.shape, dtype=np.int64)
    methods = np.zeros((5, observed.shape[0]), dtype=np.uint8)
    none = np.zeros(0, dtype=np.int64)
    for s in range(5):
        grad = none
        if s >= 3:
            grad = _gradient(values[s - 3].astype(np.uint32).view(np.float32), first, last)
        _encode_tracks(values[s], bounds, grad, z[s], methods[s])
    return z, methods


@nb.njit(cache=True)
def _decode_agents(observed, z, methods):
    """Inverse of ``_encode_agents``: position [N, S, 2], velocity [N, S, 2], heading [N, S]."""
    num_tracks, steps = observed.shape
    bounds, first, last = _track_layout(observed)
    values = np.empty((5, z.shape[1]), dtype=np.int64)
    none = np.zeros(0, dtype=np.int64)
    for s in range(5):  # positions before the velocities predicted from them
        grad = none
        if s >= 3:
            grad = _gradient(values[s - 3].astype(np.uint32).view(np.float32), first, last)
        _decode_tracks(z[s], bounds, grad, methods[s], values[s])
    floats = values.astype(np.uint32).view(np.float32)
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


# --------------------------------------------------------------------------------------------
# Map polylines
# --------------------------------------------------------------------------------------------

@nb.njit(cache=True)
def _quantise(values, scales):
    """(index of the first scale at which every float32 value is an exact integer, those
    integers), or (-1, bit patterns)."""
    q = np.empty(values.size, dtype=np.int64)
    for s in range(scales.size):
        scale = scales[s]
        exact = True
        for i in range(values.size):
            k = np.rint(np.float64(values[i]) * scale)
            # -0.0 == 0.0, but an integer cannot carry the sign: treat it as not exact.
            if abs(k) >= 2.0**31 or np.float32(k / scale) != values[i] or (
                    values[i] == 0 and math.copysign(1.0, values[i]) < 0):
                exact = False
                break
            q[i] = np.int64(k)
        if exact:
            return s, q
    return -1, values.view(np.uint32).astype(np.int64)


@nb.njit(cache=True)
def _as_float64(scale, q):
    """The float64 values of ``_quantise``'s output: the decimals themselves when quantised
    (what the map JSON held), else the float32 values."""
    if scale < 0:
        return q.astype(np.uint32).view(np.float32).astype(np.float64)
    return q.astype(np.float64) / _SCALES[scale]


@nb.njit(cache=True)
def _as_float32(scale, q):
    if scale < 0:
        return q.astype(np.uint32).view(np.float32)
    out = np.empty(q.size, dtype=np.float32)
    for i in range(q.size):
        out[i] = np.float32(np.float64(q[i]) / _SCALES[scale])
    return out


@nb.njit(cache=True)
def _predicted(scale, pred):
    """The prediction in ``_quantise``'s terms: rounded integers or float32 bit patterns
    (modulo 2**32)."""
    if scale < 0:
        bits = np.zeros(pred.size, dtype=np.float32)
        for i in range(pred.size):
            if np.isfinite(pred[i]) and abs(pred[i]) <= _F32_MAX:
                bits[i] = np.float32(pred[i])
        return bits.view(np.uint32).astype(np.int64)
    out = np.zeros(pred.size, dtype=np.int64)
    for i in range(pred.size):
        k = np.rint(pred[i] * _SCALES[scale])
        if np.isfinite(k) and abs(k) < 2.0**31:
            out[i] = np.int64(k) & _MASK
    return out


@nb.njit(cache=True)
def _block_sum(a, lo, hi):
    """numpy's pairwise sum of at most 128 values: 8 accumulators, then the rest in order."""
    n = hi - lo
    if n < 8:
        s = 0.0
        for i in range(lo, hi):
            s += a[i]
        return s
    r0, r1, r2, r3, r4, r5, r6, r7 = a[lo:lo + 8]
    i = 8
    while i < n - n % 8:
        j = lo + i
        r0, r1, r2, r3 = r0 + a[j], r1 + a[j + 1], r2 + a[j + 2], r3 + a[j + 3]
        r4, r5, r6, r7 = r4 + a[j + 4], r5 + a[j + 5], r6 + a[j + 6], r7 + a[j + 7]
        i += 8
    s = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        s += a[lo + i]
        i += 1
    return s


@nb.njit(cache=True)
def _pairwise_sum(a, lo, hi):
    """``np.sum(a[lo:hi])`` in numpy's order: longer ranges split in halves (rounded down to
    a multiple of 8) and summed recursively. The recursion runs on an explicit stack, as
    numba cannot reload a cached recursive function."""
    if hi - lo <= 128:
        return _block_sum(a, lo, hi)
    los = np.empty(64, dtype=np.int64)
    his = np.empty(64, dtype=np.int64)
    left = np.empty(64)
    waiting = np.zeros(64, dtype=np.bool_)  # frame has its left half's sum, runs its right
    los[0], his[0], waiting[0] = lo, hi, False
    top = 0
    while True:
        l, h = los[top], his[top]
        if h - l > 128:
            half = (h - l) // 2
            top += 1
            los[top], his[top], waiting[top] = l, l + half - half % 8, False
            continue
        value = _block_sum(a, l, h)
        top -= 1
        while top >= 0 and waiting[top]:  # a right half done: its frame is done too
            value = left[top] + value
            top -= 1
        if top < 0:
            return value
        left[top], waiting[top] = value, True  # a left half done: run the right half
        l, h = los[top], his[top]
        half = (h - l) // 2
        top += 1
        los[top], his[top], waiting[top] = l + half - half % 8, h, False


@nb.njit(cache=True, error_model="numpy")  # degenerate polylines divide by zero: NaN
def _add_interp_arc(points, lo, hi, out, first, num, chord, cumulative):
    """Add half of av2's ``interp_arc(num, points[:, lo:hi].T)`` (float64, same operations)
    to ``out[:, first:first + num]`` ([3, n] arrays); ``chord``, ``cumulative``: scratch."""
    n = hi - lo
    if n < 2:  # av2 is undefined here; any deterministic value predicts
        for k in range(first, first + num):
            for a in range(3):
                out[a, k] += points[a, lo] / 2.0 if n else 0.0
        return
    for i in range(n - 1):
        dx = points[0, lo + i + 1] - points[0, lo + i]
        dy = points[1, lo + i + 1] - points[1, lo + i]
        dz = points[2, lo + i + 1] - points[2, lo + i]
        chord[i] = np.sqrt(dx * dx + dy * dy + dz * dz)
    total = _pairwise_sum(chord, 0, n - 1)
    cumulative[0] = 0.0
    for i in range(n - 1):
        chord[i] = chord[i] / total
        cumulative[i + 1] = cumulative[i] + chord[i]
    step = 1.0 / (num - 1) if num > 1 else 0.0
    b = 0
    for k in range(num):
        t = 1.0 if k == num - 1 and num > 1 else k * step  # numpy's linspace(0, 1, num)
        while b < n and cumulative[b] <= t:  # np.digitize: t rises, cumulative is sorted
            b += 1
        j = b
        if j <= 0 or t <= 0:
            j = 1
        if j >= n or t >= 1:
            j = n - 1
        s = (t - cumulative[j - 1]) / chord[j - 1]
        for a in range(3):
            start = points[a, lo + j - 1]
            out[a, first + k] += (start + (points[a, lo + j] - start) * s) / 2.0


@nb.njit(cache=True)
def _midlines(edges, counts):
    """Per lane, av2's ``compute_midpoint_line`` of its two boundaries (``edges``, float64
    [3, sum(counts[:, :2])]) with its centreline's point count: [3, sum(counts[:, 2])].

    av2 halves the sum of the interpolated boundaries; halving each (exact in binary) and
    adding them in place gives the same values but for overflow and the sign of zero."""
    out = np.zeros((3, counts[:, 2].sum()))
    longest = max(counts[:, 0].max(), counts[:, 1].max()) if counts.shape[0] else 0
    chord = np.empty(longest)
    cumulative = np.empty(longest)
    e = 0
    c = 0
    for i in range(counts.shape[0]):
        _add_interp_arc(edges, e, e + counts[i, 0], out, c, counts[i, 2], chord, cumulative)
        e += counts[i, 0]
        _add_interp_arc(edges, e, e + counts[i, 1], out, c, counts[i, 2], chord, cumulative)
        e += counts[i, 1]
        c += counts[i, 2]
    return out


@nb.njit(cache=True)
def _encode_axis(values, pred):
    """(scale index, predicted, residuals, ``_quantise``'s values) of one coordinate of a set
    of polylines: plain differences, or residuals to ``pred`` (float64, or empty) if cheaper."""
    scale, q = _quantise(values, _SCALES)
    z = _differences(q, 1 if scale >= 0 else 2)
    if pred.size:
        against = q - _predicted(scale, pred)
        for i in range(against.size):
            against[i] = _zigzag(against[i])
        if _bit_cost(against) < _bit_cost(z):
            return scale, True, against, q
    return scale, False, z, q


@nb.njit(cache=True)
def _decode_axis(scale, predicted, z, pred):
    """Inverse of ``_encode_axis``: the integers or bit patterns ``_quantise`` gave."""
    if predicted:
        q = _predicted(scale, pred)
        for i in range(q.size):
            q[i] = (q[i] + _unzigzag(z[i])) & _MASK
    else:
        q = _sums(z, 1 if scale >= 0 else 2)
    if scale >= 0:  # integers modulo 2**32 back to signed ones
        for i in range(q.size):
            if q[i] >= 1 << 31:
                q[i] -= 1 << 32
    return q


@nb.njit(cache=True)
def _split_polylines(points, counts, centreline):
    """Coordinates [3, n] of the edge points (every count column but the centreline's, the
    last when ``centreline``) and of the centreline points, each in polyline order."""
    columns = counts.shape[1]
    num_centre = counts[:, columns - 1].sum() if centreline else 0
    edges = np.empty((3, points.shape[0] - num_centre), dtype=np.float32)
    centre = np.empty((3, num_centre), dtype=np.float32)
    p = e = c = 0
    for i in range(counts.shape[0]):
        for j in range(columns):
            on_centre = centreline and j == columns - 1
            for _ in range(counts[i, j]):
                for a in range(3):
                    if on_centre:
                        centre[a, c] = points[p, a]
                    else:
                        edges[a, e] = points[p, a]
                p += 1
                if on_centre:
                    c += 1
                else:
                    e += 1
    return edges, centre


@nb.njit(cache=True)
def _merge_polylines(edges, centre, counts, centreline):
    """Inverse of ``_split_polylines``."""
    columns = counts.shape[1]
    points = np.empty((edges.shape[1] + centre.shape[1], 3), dtype=np.float32)
    p = e = c = 0
    for i in range(counts.shape[0]):
        for j in range(columns):
            on_centre = centreline and j == columns - 1
            for _ in range(counts[i, j]):
                for a in range(3):
                    points[p, a] = centre[a, c] if on_centre else edges[a, e]
                p += 1
                if on_centre:
                    c += 1
                else:
                    e += 1
    return points


@nb.njit(cache=True)
def _edge_lengths(counts, centreline):
    """Point counts of the edge polylines (boundaries, crosswalk edges) in order."""
    return np.ascontiguousarray(counts[:, :counts.shape[1] - 1] if centreline else counts).ravel()


@nb.njit(cache=True, inline="always")
def _slot(table, anchors, q, i):
    """The open-addressing slot of point ``i``'s coordinates ``q[:, i]``: where an anchor with
    them is, or the empty slot for one (``table``: anchor or -1, ``anchors``: point index)."""
    mask = table.size - 1
    h = (q[0, i] * -7046029254386353131) ^ (q[1, i] * -4658895280553007687) ^ (
        q[2, i] * 6364136223846793005)  # int64 products wrap
    h = (h ^ (h >> 29)) & mask
    while True:
        anchor = table[h]
        if anchor < 0:
            return h
        j = anchors[anchor]
        if q[0, j] == q[0, i] and q[1, j] == q[1, i] and q[2, j] == q[2, i]:
            return h
        h = (h + 1) & mask


@nb.njit(cache=True)
def _endpoint_refs(q, lengths):
    """Per edge polyline ``p``, for its first and last point (slots ``2p``, ``2p + 1``): the
    distance back to the latest endpoint of an earlier polyline with the same coordinates
    (``q`` [3, n]), or 0. Neighbouring lanes share boundaries and a lane starts where its
    predecessor ends, so most endpoints are repeats."""
    refs = np.zeros(2 * lengths.size, dtype=np.int64)
    size = 16
    while size < 4 * lengths.size:
        size *= 2
    table = np.full(size, -1, dtype=np.int64)  # at most half full
    anchors = np.empty(2 * lengths.size, dtype=np.int64)
    s = 0
    for p in range(lengths.size):
        e = s + lengths[p]
        if e == s:
            continue
        for side in range(2 if e - s > 1 else 1):
            h = _slot(table, anchors, q, s if side == 0 else e - 1)
            if table[h] >= 0:
                refs[2 * p + side] = 2 * p + side - table[h]
        for side in range(2):
            anchors[2 * p + side] = s if side == 0 else e - 1
            table[_slot(table, anchors, q, anchors[2 * p + side])] = 2 * p + side
        s = e
    return refs


@nb.njit(cache=True)
def _coded_points(refs, lengths):
    """How many edge points ``refs`` leaves to code, or -1 for a reference no encoder writes."""
    starts = np.zeros(lengths.size, dtype=np.int64)
    coded = lengths.sum()
    s = 0
    for p in range(lengths.size):
        starts[p] = s
        for side in range(2):
            d = refs[2 * p + side]
            if d == 0:
                continue
            m = 2 * p + side - d
            if (side == 1 and lengths[p] < 2) or lengths[p] == 0 or m < 0 or m >= 2 * p or \
                    lengths[m // 2] == 0:
                return -1
            coded -= 1
        s += lengths[p]
    return coded


@nb.njit(cache=True, inline="always")
def _edge_prediction(q, a, i, start, order, first_value):
    """Edge point ``i`` of the polyline beginning at ``start``, axis ``a``: from its previous
    point (order 2: previous two), a polyline's first from the previous polyline's first."""
    if i == start:
        return first_value
    if order == 2 and i - 2 >= start:
        return 2 * q[a, i - 1] - q[a, i - 2]
    return q[a, i - 1]


@nb.njit(cache=True)
def _encode_edges(q, lengths, refs, orders):
    """Residuals [3, coded] of the edge points no endpoint reference covers."""
    z = np.empty((3, q.shape[1]), dtype=np.int64)
    first = np.zeros(3, dtype=np.int64)
    k = 0
    s = 0
    for p in range(lengths.size):
        e = s + lengths[p]
        for i in range(s, e):
            if (i == s and refs[2 * p]) or (i == e - 1 and i > s and refs[2 * p + 1]):
                continue
            for a in range(3):
                z[a, k] = _zigzag(q[a, i] - _edge_prediction(q, a, i, s, orders[a], first[a]))
            k += 1
        if e > s:
            first[:] = q[:, s]
        s = e
    return z[:, :k].copy()


@nb.njit(cache=True)
def _decode_edges(z, lengths, refs, orders):
    """Inverse of ``_encode_edges``: the values [3, n] (modulo 2**32)."""
    q = np.empty((3, lengths.sum()), dtype=np.int64)
    starts = np.zeros(lengths.size, dtype=np.int64)
    first = np.zeros(3, dtype=np.int64)
    k = 0
    s = 0
    for p in range(lengths.size):
        starts[p] = s
        e = s + lengths[p]
        for i in range(s, e):
            side = 0 if i == s else 1 if i == e - 1 else -1
            if side >= 0 and refs[2 * p + side]:
                m = 2 * p + side - refs[2 * p + side]
                j = starts[m // 2] + (lengths[m // 2] - 1 if m % 2 else 0)
                q[:, i] = q[:, j]
                continue
            for a in range(3):
                pred = _edge_prediction(q, a, i, s, orders[a], first[a])
                q[a, i] = (pred + _unzigzag(z[a, k])) & _MASK
            k += 1
        if e > s:
            first[:] = q[:, s]
        s = e
    return q


@nb.njit(cache=True)
def _encode_group(points, counts, centreline):
    """The endpoint references and residuals of a polyline group (lanes with
    ``centreline``, or crosswalks): edge axes x, y, z then centreline axes; and per axis
    (scale index, predicted) [6, 2]."""
    edges, centre = _split_polylines(points, counts, centreline)
    methods = np.zeros((6, 2), dtype=np.int64)
    q = np.empty((3, edges.shape[1]), dtype=np.int64)
    edges64 = np.empty(edges.shape)
    for a in range(3):
        methods[a, 0], q[a] = _quantise(edges[a], _SCALES)
        edges64[a] = _as_float64(methods[a, 0], q[a])
    lengths = _edge_lengths(counts, centreline)
    refs = _endpoint_refs(q, lengths)
    orders = np.where(methods[:3, 0] >= 0, 1, 2)  # bit patterns: second differences
    coded = _encode_edges(q, lengths, refs, orders)
    z = np.empty(coded.size + 3 * centre.shape[1], dtype=np.int64)
    z[:coded.size] = coded.ravel()
    if centreline:
        pred = _midlines(edges64, counts)
        n = coded.size
        for a in range(3):
            scale, predicted, r, _ = _encode_axis(centre[a], pred[a])
            methods[3 + a, 0] = scale
            methods[3 + a, 1] = predicted
            z[n:n + r.size] = r
            n += r.size
    return refs, z, methods


@nb.njit(cache=True)
def _decode_group(refs, z, counts, methods, centreline):
    """Inverse of ``_encode_group`` (``refs`` checked by ``_coded_points``): the points."""
    lengths = _edge_lengths(counts, centreline)
    num_edges = lengths.sum()
    num_centre = counts.sum() - num_edges
    coded = z.size - 3 * num_centre
    orders = np.where(methods[:3, 0] >= 0, 1, 2)
    q = _decode_edges(z[:coded].reshape(3, coded // 3), lengths, refs, orders)
    edges = np.empty((3, num_edges), dtype=np.float32)
    edges64 = np.empty((3, num_edges))
    for a in range(3):
        scale = methods[a, 0]
        if scale >= 0:  # integers modulo 2**32 back to signed ones
            for i in range(num_edges):
                if q[a, i] >= 1 << 31:
                    q[a, i] -= 1 << 32
        edges[a] = _as_float32(scale, q[a])
        edges64[a] = _as_float64(scale, q[a])
    centre = np.empty((3, num_centre), dtype=np.float32)
    if centreline:
        pred = _midlines(edges64, counts)
        for a in range(3):
            r = z[coded + a * num_centre:coded + (a + 1) * num_centre]
            q = _decode_axis(methods[3 + a, 0], methods[3 + a, 1] != 0, r, pred[a])
            centre[a] = _as_float32(methods[3 + a, 0], q)
    return _merge_polylines(edges, centre, counts, centreline)


# --------------------------------------------------------------------------------------------
# Parts
# --------------------------------------------------------------------------------------------

class _Writer:
    """Collects one part: header (a JSON list), byte arrays (sizes known from the header) and
    integer streams."""

    def __init__(self, header: list) -> None:
        self.header = header
        self.blocks: list[bytes] = []
        self.tokens: list[bytes] = []
        self.raw: list[bytes] = []

    def bytes(self, values: np.ndarray) -> None:
        self.blocks.append(np.ascontiguousarray(values, dtype=np.uint8).tobytes())

    def uints(self, values: np.ndarray) -> None:
        tokens, raw = _tokenize(np.ascontiguousarray(values, dtype=np.int64))
        self.tokens.append(tokens.tobytes())
        self.raw.append(raw.tobytes())

    def finish(self, magic: bytes) -> bytes:
        head = json.dumps(self.header, separators=(",", ":")).encode()
        frame = b"".join([_U32.pack(len(head)), head, *self.blocks, *self.tokens])
        raw = b"".join(self.raw)
        packed = _ZSTD.compress(frame, asbytes=True)
        return _PART.pack(magic, VERSION, len(packed), len(frame), zlib.crc32(raw)) + packed + raw


class _Reader:
    """Reads a part back in the order it was written."""

    def __init__(self, blob: memoryview, magic: bytes, what: str) -> None:
        if len(blob) < _PART.size:
            raise CodecError(f"{what} part too short")
        got, version, packed_size, frame_size, crc = _PART.unpack_from(blob)
        if got != magic or version != VERSION:
            raise CodecError(f"not a version-{VERSION} {what} part (magic {got!r}, "
                             f"version {version})")
        end = _PART.size + packed_size
        if len(blob) < end or zlib.crc32(blob[end:]) != crc:
            raise CodecError(f"corrupt {what} part (truncated or bad checksum)")
        self.raw = np.frombuffer(blob[end:], dtype=np.uint8)
        try:
            frame = _ZSTD.decompress(blob[_PART.size:end], decompressed_size=frame_size,
                                     asbytes=True)
            (head_size,) = _U32.unpack_from(frame)
            self.header = json.loads(frame[_U32.size:_U32.size + head_size])
        except (OSError, ValueError, struct.error, pa.ArrowException) as err:
            raise CodecError(f"corrupt {what} part ({err})") from err
        self.frame = np.frombuffer(frame, dtype=np.uint8)
        self.offset = _U32.size + head_size
        self.raw_pos = 0
        self.what = what

    def fields(self, count: int) -> list:
        """The header's ``count`` fields."""
        if not isinstance(self.header, list) or len(self.header) != count:
            raise CodecError(f"corrupt {self.what} part (header)")
        return self.header

    def _take(self, count: int) -> np.ndarray:
        """The next ``count`` bytes of the frame (a view)."""
        out = self.frame[self.offset:self.offset + count]
        self.offset += count
        if out.size != count or count < 0:
            raise CodecError(f"corrupt {self.what} part (stream sizes do not add up)")
        return out

    def bytes(self, count: int) -> np.ndarray:
        return self._take(count).copy()  # writable, and not pinning the whole frame

    def uints(self, count: int, out: np.ndarray | None = None) -> np.ndarray:
        """The next ``count`` integers (int64), into ``out`` if given."""
        out = np.empty(count, dtype=np.int64) if out is None else out
        self.raw_pos, ok = _untokenize(self._take(count), self.raw, self.raw_pos, out)
        if not ok:
            raise CodecError(f"corrupt {self.what} part (bad integer stream)")
        return out

    def done(self) -> None:
        if self.offset != self.frame.size or self.raw_pos != self.raw.size:
            raise CodecError(f"corrupt {self.what} part (stream sizes do not add up)")


_UUID, _INTEGERS, _OTHER = range(3)


@nb.njit(cache=True)
def _classify_ids(chars):
    """Whether every id, as code points [M, W] (NUL-padded), is a canonical lowercase UUID
    or a decimal below 2**32 written as Python writes it (no sign, no leading zero).

    Returns (_UUID, _INTEGERS or _OTHER, UUID bytes [M, 16], integers [M]).
    """
    m, width = chars.shape
    uuids = np.zeros((m, 16), dtype=np.uint8)
    integers = np.zeros(m, dtype=np.int64)
    uuid = m > 0 and width == 36
    integer = width <= 10  # 11 digits are at least 10**10
    for r in range(m):
        nibble = 0
        for j in range(36 if uuid else 0):  # a shorter id has NULs where characters should be
            c = np.int64(chars[r, j])
            dash = j == 8 or j == 13 or j == 18 or j == 23
            if dash:
                value = 0 if c == 45 else 16  # "-"
            else:
                value = c - 48 if 48 <= c <= 57 else c - 87 if 97 <= c <= 102 else 16
            if value > 15:
                uuid = False
                break
            if not dash:
                uuids[r, nibble >> 1] |= value << (4 * (1 - (nibble & 1)))
                nibble += 1
        if integer:
            value = 0
            length = 0
            while length < width and 48 <= chars[r, length] <= 57:
                value = value * 10 + np.int64(chars[r, length]) - 48
                length += 1
            for j in range(length, width):
                if chars[r, j] != 0:
                    integer = False
            if length == 0 or (length > 1 and chars[r, 0] == 48) or value >= 2**32:
                integer = False
            integers[r] = value
        if not uuid and not integer:
            break
    return (_UUID if uuid else _INTEGERS if integer else _OTHER), uuids, integers


def _id_kind(track_id: np.ndarray, av_index: int) -> tuple[str, np.ndarray | None]:
    """How the ids other than the AV's are stored: 16-byte UUIDs (AV2's usual ids, returned
    as bytes [M, 16]), integers (its older ones, returned [M]) or as JSON strings."""
    if track_id[av_index] != _AV:
        return "json", None
    others = np.delete(track_id, av_index)
    chars = others.view(np.uint32).reshape(others.size, -1)
    kind, uuids, integers = _classify_ids(chars)
    if kind == _UUID:
        return "uuid", uuids
    if kind == _INTEGERS:
        return "int", integers
    return "json", None


def encode_scene(record: ScenarioRecord) -> bytes:
    """The scene part of ``record``: scalars, tracks and the per-step agent arrays."""
    kind, ids = _id_kind(record.track_id, record.av_index)
    out = _Writer([*(getattr(record, name) for name in _SCALAR_FIELDS), len(record.track_id),
                   kind, record.track_id.tolist() if kind == "json" else None])
    observed = np.ascontiguousarray(record.observed)
    out.bytes(record.track_type)
    out.bytes(record.track_category)
    out.bytes(np.packbits(observed))
    if kind == "uuid":
        out.bytes(ids)
    z, methods = _encode_agents(
        observed, *(np.ascontiguousarray(a, dtype=np.float32).view(np.uint32) for a in (
            record.position, record.velocity, record.heading[..., None])))
    out.bytes(methods)
    if kind == "int":
        out.uints(_differences(ids, 1))
    for stream in z:
        out.uints(stream)
    return out.finish(SCENE_MAGIC)


def decode_scene(blob: bytes | bytearray | memoryview | pa.Buffer) -> dict:
    """The ScenarioRecord fields of a scene part, by name."""
    part = _Reader(memoryview(blob), SCENE_MAGIC, "scene")
    *scalars, num_tracks, kind, listed = part.fields(len(_SCALAR_FIELDS) + 3)
    av = scalars[_SCALAR_FIELDS.index("av_index")]
    track_type = part.bytes(num_tracks)
    track_category = part.bytes(num_tracks)
    observed = np.unpackbits(part.bytes((num_tracks * TOTAL_STEPS + 7) // 8),
                             count=num_tracks * TOTAL_STEPS)
    observed = observed.reshape(num_tracks, TOTAL_STEPS).view(bool)
    if kind == "uuid":
        nibbles = part.bytes(16 * (num_tracks - 1))[:, None] >> np.array([4, 0], np.uint8)
        text = np.full((num_tracks - 1, 36), ord("-"), dtype=np.uint8)
        text[:, _UUID_HEX] = _HEX_DIGITS[nibbles & 15].reshape(-1, 32)
        ids = text.view("S36").ravel().astype(str).tolist()
    methods = part.bytes(5 * num_tracks).reshape(5, num_tracks)
    if kind == "int":
        ids = [str(v) for v in _sums(part.uints(num_tracks - 1), 1).tolist()]
    if kind == "json":
        track_id = listed
    else:
        track_id = ids[:av] + [_AV] + ids[av:]
    z = np.empty((5, int(observed.sum())), dtype=np.int64)
    for stream in z:
        part.uints(stream.size, stream)
    part.done()
    if (methods[:3] > _D3).any() or (methods > _GRAD).any():
        raise CodecError("corrupt scene part (unknown predictor)")
    position, velocity, heading = _decode_agents(observed, z, methods)
    return {
        **dict(zip(_SCALAR_FIELDS, scalars, strict=True)),
        "track_id": np.asarray(track_id, dtype=str),
        "track_type": track_type,
        "track_category": track_category,
        "observed": observed,
        "position": position,
        "heading": heading,
        "velocity": velocity,
    }


def encode_map(record: ScenarioRecord) -> bytes:
    """The map part of ``record``: polylines, lane attributes, topology."""
    out = _Writer([record.lane_counts.shape[0], record.crosswalk_counts.shape[0],
                   record.topology_type.size])  # then the axes of each polyline group
    out.bytes(record.lane_type)
    out.bytes(record.lane_is_intersection)
    out.bytes(record.lane_mark_type.ravel())
    out.bytes(record.topology_type)
    out.uints(record.lane_counts.ravel())
    out.uints(record.crosswalk_counts.ravel())
    src, dst = record.topology_edge_index
    out.uints(_differences(dst, 1))  # lane-major: small steps
    out.uints(_differences((src - dst) & _MASK, 1))
    for group, centreline in _GROUPS:
        refs, z, methods = _encode_group(
            np.ascontiguousarray(getattr(record, f"{group}_points"), dtype=np.float32),
            getattr(record, f"{group}_counts").astype(np.int64), centreline)
        out.header.append(methods[:6 if centreline else 3].tolist())
        out.uints(refs)
        out.uints(z)
    return out.finish(MAP_MAGIC)


def decode_map(blob: bytes | bytearray | memoryview | pa.Buffer) -> dict:
    """The ScenarioRecord fields of a map part, by name."""
    part = _Reader(memoryview(blob), MAP_MAGIC, "map")
    lanes, crosswalks, edges, *group_axes = part.fields(3 + len(_GROUPS))
    lane_type = part.bytes(lanes)
    lane_is_intersection = part.bytes(lanes)
    lane_mark_type = part.bytes(2 * lanes).reshape(lanes, 2)
    topology_type = part.bytes(edges)
    lane_counts = part.uints(3 * lanes).astype(np.int32).reshape(lanes, 3)
    crosswalk_counts = part.uints(2 * crosswalks).astype(np.int32).reshape(crosswalks, 2)
    dst = _sums(part.uints(edges), 1)
    src = (dst + _sums(part.uints(edges), 1)) & _MASK
    if 3 * (int(lane_counts.sum()) + int(crosswalk_counts.sum())) > part.frame.size:
        raise CodecError("corrupt map part (point counts)")  # before allocating the points
    points = {}
    for (group, centreline), axes in zip(_GROUPS, group_axes, strict=True):
        counts = (lane_counts if centreline else crosswalk_counts).astype(np.int64)
        if len(axes) != (6 if centreline else 3) or any(
                scale not in (-1, 0, 1) or predicted not in (0, 1) for scale, predicted in axes):
            raise CodecError("corrupt map part (unknown coordinate method)")
        methods = np.zeros((6, 2), dtype=np.int64)
        methods[:len(axes)] = axes
        lengths = _edge_lengths(counts, centreline)
        refs = part.uints(2 * lengths.size)
        coded = _coded_points(refs, lengths)
        if coded < 0:
            raise CodecError("corrupt map part (bad endpoint reference)")
        num_centre = int(counts.sum() - lengths.sum())
        points[group] = _decode_group(refs, part.uints(3 * (coded + num_centre)), counts,
                                      methods, centreline)
    part.done()
    return {
        "lane_points": points["lane"],
        "lane_counts": lane_counts,
        "lane_type": lane_type,
        "lane_is_intersection": lane_is_intersection,
        "lane_mark_type": lane_mark_type,
        "crosswalk_points": points["crosswalk"],
        "crosswalk_counts": crosswalk_counts,
        "topology_edge_index": np.stack([src, dst]),
        "topology_type": topology_type,
    }


# --------------------------------------------------------------------------------------------
# Record <-> blob
# --------------------------------------------------------------------------------------------

def decode_parts(scene: bytes | bytearray | memoryview | pa.Buffer,
                 map_part: bytes | bytearray | memoryview | pa.Buffer) -> ScenarioRecord:
    """The record of a scene part and its map part; raises CodecError on bad input."""
    return ScenarioRecord(**decode_scene(scene), **decode_map(map_part))


def encode_record(record: ScenarioRecord) -> bytes:
    """Serialise ``record`` losslessly (float32 values bit-exact), as one blob."""
    scene = encode_scene(record)
    return _RECORD.pack(MAGIC, VERSION, len(scene)) + scene + encode_map(record)


def decode_record(blob: bytes | bytearray | memoryview | pa.Buffer) -> ScenarioRecord:
    """Inverse of ``encode_record``; raises CodecError on a blob it did not write."""
    view = memoryview(blob)
    if len(view) < _RECORD.size:
        raise CodecError("blob too short")
    magic, version, scene_size = _RECORD.unpack_from(view)
    if magic != MAGIC or version != VERSION:
        raise CodecError(f"not a version-{VERSION} scenario record (magic {magic!r}, "
                         f"version {version})")
    end = _RECORD.size + scene_size
    return decode_parts(view[_RECORD.size:end], view[end:])

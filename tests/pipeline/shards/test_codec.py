"""encode_record / decode_record: bit-exact round trips, identical windows, compactness."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.config import TOTAL_STEPS, V40_70, V50_60
from pipeline.shards.codec import CodecError, decode_record, encode_record
from pipeline.shards.scenario import ScenarioRecord
from pipeline.shards.windows import cut_window


def assert_same_record(a: ScenarioRecord, b: ScenarioRecord) -> None:
    arrays_a, arrays_b = a.to_arrays(), b.to_arrays()
    assert arrays_a.keys() == arrays_b.keys()
    for key, value in arrays_a.items():
        other = arrays_b[key]
        assert value.dtype == other.dtype and value.shape == other.shape, key
        if value.dtype.kind == "f":  # bit patterns: -0.0 and NaN payloads included
            value, other = value.view(np.uint32), other.view(np.uint32)
        np.testing.assert_array_equal(value, other, err_msg=key)


def test_round_trip_gives_identical_windows(fixture_id, records):
    rec = records(fixture_id)
    blob = encode_record(rec)
    back = decode_record(blob)
    assert_same_record(rec, back)
    for variant in (V50_60, V40_70):
        for current in variant.frame_steps:
            args = variant.num_historical_steps, variant.num_future_steps, current
            want, got = cut_window(rec, *args), cut_window(back, *args)
            for key, value in want.items():
                assert got[key].dtype == value.dtype, key
                np.testing.assert_array_equal(got[key], value, err_msg=key)
    assert encode_record(back) == blob  # deterministic


def test_encoding_is_compact(fixture_id, records, fixtures_dir):
    """Well below the raw files; the pit fixtures are whole-log maps with 107-145 tracks."""
    rec = records(fixture_id)
    raw = sum(p.stat().st_size for p in (fixtures_dir / fixture_id).iterdir())
    size = len(encode_record(rec))
    assert size < raw / 4
    assert size < (40_000 if rec.city == "austin" else 110_000)


def test_buffers_of_any_kind_decode(records, austin):
    import pyarrow as pa

    blob = encode_record(records(austin))
    for kind in (bytes, bytearray, memoryview, pa.py_buffer):
        assert decode_record(kind(blob)).scenario_id == austin


def _noisy(rec: ScenarioRecord, rng: np.random.Generator) -> ScenarioRecord:
    """Float32 values no transform predicts: random finite bits, signed zeros, extremes."""
    specials = np.array([0.0, -0.0, np.finfo(np.float32).max, -np.finfo(np.float32).tiny,
                         np.finfo(np.float32).smallest_subnormal], dtype=np.float32)

    def scramble(a: np.ndarray, where: np.ndarray | None = None) -> np.ndarray:
        bits = rng.integers(0, 2**32, a.shape, dtype=np.uint64).astype(np.uint32)
        bits &= ~np.uint32(0x40000000)  # exponents below 255: finite
        out = bits.view(np.float32)
        if where is None:
            out.flat[:specials.size] = specials
            return out
        out = np.where(where, out, np.float32(0.0))  # unobserved steps hold +0.0
        rows = np.argwhere(where[..., 0] if where.ndim == 3 else where)[:specials.size]
        out[tuple(rows.T)] = specials[:len(rows), None] if out.ndim == 3 else specials[:len(rows)]
        return out

    observed = rec.observed.copy()
    observed[0] = False  # a track with nothing at all
    observed[1, :] = False
    observed[1, TOTAL_STEPS - 1] = True  # a single step
    keep = observed[..., None]
    return dataclasses.replace(
        rec, observed=observed, position=scramble(rec.position, keep),
        velocity=scramble(rec.velocity, keep), heading=scramble(rec.heading, observed),
        lane_points=scramble(rec.lane_points), crosswalk_points=scramble(rec.crosswalk_points))


def test_round_trip_of_unpredictable_values(records, austin):
    rec = _noisy(records(austin), np.random.default_rng(3))
    assert_same_record(rec, decode_record(encode_record(rec)))


def test_signed_zero_in_a_quantised_map(records, austin):
    rec = records(austin)
    points = rec.lane_points.copy()
    points[5, 2] = -0.0  # the other values are whole centimetres: the sign must survive
    signed = dataclasses.replace(rec, lane_points=points)
    back = decode_record(encode_record(signed))
    assert np.signbit(back.lane_points[5, 2])
    assert_same_record(signed, back)


def test_round_trip_without_crosswalks_or_topology(records, austin):
    rec = records(austin)
    bare = dataclasses.replace(
        rec, crosswalk_points=np.zeros((0, 3), np.float32),
        crosswalk_counts=np.zeros((0, 2), np.int32),
        topology_edge_index=np.zeros((2, 0), np.int64), topology_type=np.zeros(0, np.uint8))
    back = decode_record(encode_record(bare))
    assert_same_record(bare, back)
    assert back.map_features["map_polygon__num_nodes"] == rec.lane_counts.shape[0]


@pytest.mark.parametrize("mangle", [lambda b: b[:3], lambda b: b"XXXX" + b[4:],
                                    lambda b: b[:len(b) // 2], lambda b: b[:5] + b"\0" + b[6:]])
def test_corrupt_blobs_are_rejected(records, austin, mangle):
    blob = encode_record(records(austin))
    with pytest.raises(CodecError):
        decode_record(mangle(blob))

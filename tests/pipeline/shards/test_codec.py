"""encode_record / decode_record: bit-exact round trips, identical windows, compactness."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from av2.geometry.interpolate import compute_midpoint_line

from pipeline.config import TOTAL_STEPS, V40_70, V50_60
from pipeline.shards import codec
from pipeline.shards.codec import (
    CodecError,
    decode_parts,
    decode_record,
    encode_map,
    encode_record,
    encode_scene,
)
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


def test_parts_round_trip_and_reproduce_the_reference(fixture_id, records, parity_features):
    """The acceptance arrays, exactly, from the two parts a shard stores."""
    rec = records(fixture_id)
    back = decode_parts(encode_scene(rec), encode_map(rec))
    assert_same_record(rec, back)
    expected = parity_features(fixture_id)
    for key, value in cut_window(back, 50, 60, 49).items():
        assert value.dtype == expected[key].dtype, key
        np.testing.assert_array_equal(value, expected[key], err_msg=key)


def test_encoding_is_compact(fixture_id, records, fixtures_dir):
    """Well below the raw files; the pit fixtures are whole-log maps with 107-145 tracks.
    (Version 1 took 34.5 KB for austin, 84-106 KB for pit.)"""
    rec = records(fixture_id)
    raw = sum(p.stat().st_size for p in (fixtures_dir / fixture_id).iterdir())
    size = len(encode_record(rec))
    assert size < raw / 7
    assert size < (31_000 if rec.city == "austin" else 87_000)
    assert len(encode_map(rec)) < (4_000 if rec.city == "austin" else 9_500)


def test_midline_predictor_is_av2s(fixture_id, records, fixtures_dir):
    """The centreline predictor computes av2's compute_midpoint_line bit for bit (from the
    map JSON's float64 boundaries); on pit maps it is how the centrelines were made, so the
    map part stores them as zero residuals."""
    rec = records(fixture_id)
    data = json.loads((fixtures_dir / fixture_id / f"log_map_archive_{fixture_id}.json")
                      .read_text())
    lanes = list(data["lane_segments"].values())
    xyz = [[[p[k] for k in "xyz"] for p in line] for lane in lanes for line in (
        lane["left_lane_boundary"], lane["right_lane_boundary"])]
    edges = np.concatenate([np.array(line) for line in xyz]).T.copy()
    got = codec._midlines(edges, rec.lane_counts.astype(np.int64))
    want = np.concatenate([compute_midpoint_line(np.array(xyz[2 * i]), np.array(xyz[2 * i + 1]),
                                                 len(lane["centerline"]))[0]
                           for i, lane in enumerate(lanes)])
    np.testing.assert_array_equal(got.T, want)
    if rec.city == "pit":
        *_, methods = codec._encode_group(rec.lane_points, rec.lane_counts.astype(np.int64), True)
        assert methods[3:, 1].all()  # every centreline axis by the predictor


def test_endpoint_references(fixture_id, records):
    """Two thirds of the boundary endpoints repeat an earlier one: stored as references."""
    rec = records(fixture_id)
    refs, *_ = codec._encode_group(rec.lane_points, rec.lane_counts.astype(np.int64), True)
    assert (refs > 0).mean() > 0.6
    lengths = np.array([2, 2, 1])
    assert codec._coded_points(np.array([0, 0, 2, 2, 0, 0]), lengths) == 3
    for bad in ([0, 0, 5, 0, 0, 0], [0, 0, 0, 1, 0, 0], [0, 0, 0, 0, 0, 3], [1, 0, 0, 0, 0, 0]):
        assert codec._coded_points(np.array(bad), lengths) == -1  # no such earlier endpoint


@pytest.mark.parametrize("n", [0, 1, 7, 8, 9, 128, 129, 200, 1000, 4099])
def test_pairwise_sum_is_numpys(n):
    values = np.random.default_rng(n).random(n) * 10.0 ** np.random.default_rng(n).uniform(
        -3, 3, n)
    assert codec._pairwise_sum(values, 0, n) == np.sum(values)


def test_integer_streams_round_trip():
    values = np.array([0, 1, 2, 3, 4, 5, 7, 8, 255, 256, 2**31 - 1, 2**31, 2**32 - 1] * 3 +
                      list(np.random.default_rng(1).integers(0, 2**32, 1000)), dtype=np.int64)
    tokens, raw = codec._tokenize(values)
    out = np.empty_like(values)
    end, ok = codec._untokenize(tokens, raw, 0, out)
    assert ok and end == raw.size
    np.testing.assert_array_equal(out, values)
    assert not codec._untokenize(tokens, raw[:-1], 0, out)[1]  # bits missing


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


def test_round_trip_of_unpredictable_values(records, fixture_id):
    rec = _noisy(records(fixture_id), np.random.default_rng(3))
    assert_same_record(rec, decode_record(encode_record(rec)))


def test_round_trip_of_degenerate_polylines(records, austin):
    """Boundaries of one point or of repeated points (no midline av2 could compute: the
    predictor turns NaN into zero, on both sides) and centrelines far from the midline."""
    rec = records(austin)
    counts = rec.lane_counts.copy()
    points = np.split(rec.lane_points, np.cumsum(counts.ravel())[:-1])
    points[0] = points[0][:1]  # lane 0: a one-point left boundary
    points[3] = np.repeat(points[3][:1], len(points[3]), axis=0)  # lane 1: repeated points
    points[5] = points[5] + np.float32(1e4)  # lane 1: its centreline far away
    points[8] = np.full_like(points[8], np.nan)  # lane 2: a NaN centreline
    counts[0, 0] = 1
    odd = dataclasses.replace(rec, lane_points=np.concatenate(points), lane_counts=counts)
    assert_same_record(odd, decode_record(encode_record(odd)))


@pytest.mark.parametrize("names", [("AV", "007"), ("AV", "x-1"), ("ego", "12"),
                                   ("AV", "0A1E6F0A-1817-4A98-B02E-DB8C9327D151")])
def test_round_trip_of_other_track_ids(records, austin, names):
    """Unless all ids but the AV's are canonical UUIDs or integers, they go as strings."""
    rec = records(austin)
    track_id = rec.track_id.tolist()
    other = next(i for i in range(len(track_id)) if i != rec.av_index)
    track_id[rec.av_index], track_id[other] = names
    renamed = dataclasses.replace(rec, track_id=np.asarray(track_id, dtype=str))
    assert codec._id_kind(renamed.track_id, renamed.av_index)[0] == "json"
    assert_same_record(renamed, decode_record(encode_record(renamed)))


@pytest.mark.parametrize("change", ["split", "non-ascii", "upper"])
def test_near_uuids_go_as_strings(records, fixture_id, change):
    """Ids that only look like UUIDs once joined, or differ from one in a character."""
    rec = records(fixture_id)
    if rec.city == "austin":
        pytest.skip("integer track ids")
    track_id = rec.track_id.tolist()
    a, b = [i for i in range(len(track_id)) if i != rec.av_index][:2]
    if change == "split":  # 35 + 37 characters whose concatenation is two UUIDs
        track_id[a], track_id[b] = track_id[a][:-1], track_id[a][-1] + track_id[b]
    elif change == "non-ascii":
        track_id[a] = track_id[a][:-1] + "\u00e9"
    else:
        track_id[a] = track_id[a].upper()
    renamed = dataclasses.replace(rec, track_id=np.asarray(track_id, dtype=str))
    assert codec._id_kind(renamed.track_id, renamed.av_index)[0] == "json"
    assert_same_record(renamed, decode_record(encode_record(renamed)))


def test_track_id_kinds(records, fixture_id):
    rec = records(fixture_id)
    assert codec._id_kind(rec.track_id, rec.av_index)[0] == ("int" if rec.city == "austin"
                                                              else "uuid")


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


def _flip(blob: bytes, at: int) -> bytes:
    return blob[:at] + bytes([blob[at] ^ 0x5A]) + blob[at + 1:]


@pytest.mark.parametrize("mangle", [
    lambda b: b[:3], lambda b: b"XXXX" + b[4:], lambda b: b[:len(b) // 2],
    lambda b: _flip(b, 5),  # the scene part's size
    lambda b: _flip(b, 40),  # in the scene part's zstd frame
    lambda b: _flip(b, len(b) - 3),  # in the map part's raw bits
    lambda b: b + b"\0",
])
def test_corrupt_blobs_are_rejected(records, austin, mangle):
    blob = encode_record(records(austin))
    with pytest.raises(CodecError):
        decode_record(mangle(blob))


def test_parts_are_not_interchangeable(records, austin):
    rec = records(austin)
    with pytest.raises(CodecError, match="map part"):
        decode_parts(encode_scene(rec), encode_scene(rec))

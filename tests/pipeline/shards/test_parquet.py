"""read_flat: the numba Parquet reader agrees with pyarrow on every layout it accepts, and
declines (``None``, for the pyarrow path) every layout or corruption it does not handle."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.shards import scenario
from pipeline.shards.parquet import read_flat
from pipeline.shards.scenario import load_scenario, scenario_paths

COLUMNS = scenario._FLAT_COLUMNS


def expected(path: Path, columns: dict[str, str]) -> dict[str, object]:
    """What read_flat must return, from pyarrow."""
    table = pq.read_table(path, columns=list(columns))
    out = {}
    for name, kind in columns.items():
        values = table.column(name).to_pylist()
        if kind == "first":
            out[name] = values[0]
        elif kind == "string":
            out[name] = values
        else:
            out[name] = np.array(values, dtype=np.float64 if kind == "float" else np.int64)
    return out


def assert_reads(path: Path, columns: dict[str, str] = COLUMNS) -> None:
    got = read_flat(path, columns)
    assert got is not None, "read_flat declined a layout it handles"
    want = expected(path, columns)
    assert set(got) == set(want)
    for name, kind in columns.items():
        if kind == "string":
            codes, names = got[name]
            assert codes.dtype == np.int64 and len(set(names)) == len(names), name
            first_seen = list(dict.fromkeys(want[name]))
            assert names == first_seen, name  # codes number values by first appearance
            assert [names[c] for c in codes] == want[name], name
        elif kind == "first":
            assert got[name] == want[name] and type(got[name]) is type(want[name]), name
        else:
            assert got[name].dtype == want[name].dtype, name
            np.testing.assert_array_equal(got[name], want[name], err_msg=name)


@pytest.fixture(scope="module")
def table(fixtures_dir) -> pa.Table:
    """A real scenario table (pit: dictionary-encoded by its writer)."""
    parquet, _ = scenario_paths(fixtures_dir / "74c82fc9-f331-576d-b2c5-30186eea1a0c")
    return pq.read_table(parquet)


def test_the_fixtures(fixtures_dir, fixture_id):
    """Both writers of the fixtures: fastparquet (AV2's own files: PLAIN, v1 pages) and
    parquet-cpp (dictionary pages)."""
    parquet, _ = scenario_paths(fixtures_dir / fixture_id)
    assert_reads(parquet)


WRITES = {
    "plain snappy v1": dict(use_dictionary=False),
    "dictionary uncompressed": dict(compression="none"),
    "plain uncompressed v2": dict(use_dictionary=False, compression="none",
                                  data_page_version="2.0"),
    "dictionary snappy v2": dict(data_page_version="2.0"),
    "small pages": dict(data_page_size=1024, write_batch_size=64),
    "small pages v2 plain": dict(data_page_size=1024, write_batch_size=64,
                                 data_page_version="2.0", use_dictionary=False),
    "row groups": dict(row_group_size=1000),
    "dictionary fallback": dict(dictionary_pagesize_limit=512),
}


@pytest.mark.parametrize("options", WRITES.values(), ids=list(WRITES))
def test_writer_layouts(tmp_path, table, options):
    path = tmp_path / "scenario.parquet"
    pq.write_table(table, path, **options)
    assert_reads(path)


def test_required_int32_and_dictionaries_per_row_group(tmp_path, table):
    """Non-nullable columns (no definition levels), INT32 values, and one dictionary per row
    group (the codes of a value are the same in all of them)."""
    n = table.num_rows
    schema = pa.schema([pa.field("timestep", pa.int32(), nullable=False),
                        pa.field("position_x", pa.float64(), nullable=False),
                        pa.field("track_id", pa.string(), nullable=False)])
    small = pa.table([pa.array(np.arange(n) % 110 - 5, pa.int32()),
                      table.column("position_x"), table.column("track_id")], schema=schema)
    path = tmp_path / "required.parquet"
    pq.write_table(small, path, row_group_size=n // 3)
    assert pq.ParquetFile(path).metadata.num_row_groups > 1
    assert_reads(path, {"timestep": "int", "position_x": "float", "track_id": "string"})
    assert read_flat(path, {"timestep": "first"})["timestep"] == -5


def rewrite(tmp_path: Path, table: pa.Table, **options) -> Path:
    path = tmp_path / "scenario.parquet"
    pq.write_table(table, path, **options)
    return path


DECLINED = {
    "zstd": lambda t, p: rewrite(p, t, compression="zstd"),
    "gzip": lambda t, p: rewrite(p, t, compression="gzip"),
    "delta encoding": lambda t, p: rewrite(p, t, use_dictionary=False,
                                           column_encoding={"timestep": "DELTA_BINARY_PACKED"}),
    "byte stream split": lambda t, p: rewrite(p, t, use_dictionary=False,
                                              column_encoding={"heading": "BYTE_STREAM_SPLIT"}),
    "nulls": lambda t, p: rewrite(p, t.set_column(
        t.schema.get_field_index("heading"), "heading",
        pa.array([None] + t.column("heading").to_pylist()[1:], pa.float64()))),
    "a nested column": lambda t, p: rewrite(p, t.append_column(
        "tags", pa.array([[1]] * t.num_rows, pa.list_(pa.int64())))),
    "timestamps": lambda t, p: rewrite(p, t.set_column(
        t.schema.get_field_index("timestep"), "timestep",
        t.column("timestep").cast(pa.timestamp("s")))),
    "binary ids": lambda t, p: rewrite(p, t.set_column(
        t.schema.get_field_index("track_id"), "track_id",
        t.column("track_id").cast(pa.binary()))),
    "float timesteps": lambda t, p: rewrite(p, t.set_column(
        t.schema.get_field_index("timestep"), "timestep",
        t.column("timestep").cast(pa.float64()))),
    "missing column": lambda t, p: rewrite(p, t.drop_columns(["heading"])),
    "truncated": lambda t, p: (lambda f: f.write_bytes(f.read_bytes()[:-100]) and f)(
        rewrite(p, t)),
    "not parquet": lambda t, p: (p / "x.parquet").write_bytes(b"PAR1" * 100) and p / "x.parquet",
    "missing file": lambda t, p: p / "nothing.parquet",
}


@pytest.mark.parametrize("make", DECLINED.values(), ids=list(DECLINED))
def test_declines(tmp_path, table, make):
    assert read_flat(make(table, tmp_path), COLUMNS) is None


@pytest.mark.parametrize("fixture", ["0a1e6f0a-1817-4a98-b02e-db8c9327d151",
                                     "74c82fc9-f331-576d-b2c5-30186eea1a0c"], ids=["plain", "dict"])
def test_corrupt_bytes_never_crash(tmp_path, fixtures_dir, fixture):
    """Flipped bits anywhere (footer, page headers, snappy streams, values): the reader
    declines or returns what pyarrow returns, and never reads outside the file."""
    parquet, _ = scenario_paths(fixtures_dir / fixture)
    raw = bytearray(parquet.read_bytes())
    rng = random.Random(0)
    path = tmp_path / "corrupt.parquet"
    footer = len(raw) - 8 - int.from_bytes(raw[-8:-4], "little")
    positions = [rng.randrange(4, len(raw) - 8) for _ in range(150)]
    positions += [rng.randrange(footer, len(raw) - 8) for _ in range(150)]
    for position in positions:
        corrupt = bytearray(raw)
        corrupt[position] ^= 1 << rng.randrange(8)
        path.write_bytes(bytes(corrupt))
        got = read_flat(path, COLUMNS)
        if got is None:
            continue
        try:
            want = expected(path, COLUMNS)
        except (OSError, pa.ArrowException):
            continue  # pyarrow rejects what we read: the record checks decide
        for name, kind in COLUMNS.items():
            if kind == "string":
                assert [got[name][1][c] for c in got[name][0]] == want[name], (position, name)
            elif kind == "first":
                assert got[name] == want[name], (position, name)
            else:
                np.testing.assert_array_equal(got[name], want[name], err_msg=f"{position}")


def test_the_pyarrow_path_gives_the_same_records(fixtures_dir, fixture_id, records,
                                                 monkeypatch):
    """What load_scenario makes of a file does not depend on which reader read it."""
    monkeypatch.setattr(scenario, "read_flat", lambda path, columns: None)
    slow = load_scenario(fixtures_dir / fixture_id)
    fast = records(fixture_id)
    for name, value in fast.to_arrays().items():
        np.testing.assert_array_equal(getattr(slow, name), value, err_msg=name)

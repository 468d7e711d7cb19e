"""The shard format, written down once: two Parquet tables per shard.

``shard-NNNNN.parquet`` has one row per scenario; ``maps-NNNNN.parquet`` one row per
distinct map, keyed by ``map_id`` (a hash of the map's content), so that scenarios sharing a
map (those of one log) store it once. Per-scenario arrays are list columns (one list per
row); a per-element vector is a fixed-size list, e.g. ``lane_points`` is
``list<fixed_size_list<float32, 3>>``. Agent states are stored as AV2's parquet stores them:
one entry per observed (track, step), ordered by track then step, with AV2's column names.
Codes (``track_type``, ``lane_type``, ...) index the vocabularies in ``VOCABS``, which the
files' schema metadata also carries. A map table of AV1 sequences carries two more lane
columns (``LANE_ATTRIBUTE_LISTS``: turn direction and traffic control, which AV2's maps lack);
an AV2 map table is exactly ``MAP_SCHEMA``. Any Parquet reader opens a shard, e.g.
``polars.read_parquet("data/shards/val/shard-00000.parquet")``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from model.variant import Dataset
from pipeline.shards.scenario import (
    LANE_ATTRIBUTE_FIELDS,
    MAP_FIELDS,
    STATE_COLUMNS,
    ScenarioRecord,
    per_step_states,
)
from pipeline.shards.vocab import VOCABS

SCENE_SCALARS = {"scenario_id": pa.string(), "city": pa.string(), "num_steps": pa.int16(),
                 "focal_index": pa.int32(), "av_index": pa.int32(), "map_id": pa.string()}
# name: (numpy dtype, shape of one element) of each list column.
SCENE_LISTS = {
    "track_id": (str, ()),
    "track_type": (np.uint8, ()),
    "track_category": (np.uint8, ()),
    "obs_track": (np.int32, ()),  # index into track_id
    "obs_step": (np.uint8, ()),
    "position_x": (np.float32, ()),
    "position_y": (np.float32, ()),
    "heading": (np.float32, ()),
    "velocity_x": (np.float32, ()),
    "velocity_y": (np.float32, ()),
}
MAP_LISTS = {
    "lane_points": (np.float32, (3,)),
    "lane_counts": (np.int32, (3,)),
    "lane_type": (np.uint8, ()),
    "lane_is_intersection": (np.uint8, ()),
    "lane_mark_type": (np.uint8, (2,)),
    "crosswalk_points": (np.float32, (3,)),
    "crosswalk_counts": (np.int32, (2,)),
    "topology_edge_index": (np.int32, (2,)),  # [E, 2] (neighbour, lane): the record's .T
    "topology_type": (np.uint8, ()),
    "midline_points": (np.float32, (3,)),
    "midline_counts": (np.int32, ()),
}
assert tuple(MAP_LISTS) == MAP_FIELDS
LANE_ATTRIBUTE_LISTS = {
    "lane_turn_direction": (np.uint8, ()),
    "lane_traffic_control": (np.uint8, ()),
}
assert tuple(LANE_ATTRIBUTE_LISTS) == LANE_ATTRIBUTE_FIELDS


def _arrow_type(dtype, shape: tuple[int, ...]) -> pa.DataType:
    inner = pa.string() if dtype is str else pa.from_numpy_dtype(dtype)
    for size in reversed(shape):
        inner = pa.list_(inner, size)
    return pa.list_(inner)


_METADATA = {"tempens.vocabs": json.dumps(VOCABS)}
SCENE_SCHEMA = pa.schema([*SCENE_SCALARS.items(),
                          *((k, _arrow_type(*v)) for k, v in SCENE_LISTS.items())], _METADATA)
MAP_SCHEMA = pa.schema([("map_id", pa.string()),
                        *((k, _arrow_type(*v)) for k, v in MAP_LISTS.items())], _METADATA)
ATTRIBUTED_MAP_LISTS = {**MAP_LISTS, **LANE_ATTRIBUTE_LISTS}
ATTRIBUTED_MAP_SCHEMA = pa.schema([("map_id", pa.string()), *(
    (k, _arrow_type(*v)) for k, v in ATTRIBUTED_MAP_LISTS.items())], _METADATA)


def map_table_format(rows: list[dict]) -> tuple[pa.Schema, dict]:
    """The map table's schema and list columns for ``rows`` (``map_row``): the attributed one
    when the maps carry lane attributes (AV1), ``MAP_SCHEMA`` otherwise."""
    attributed = bool(rows) and LANE_ATTRIBUTE_FIELDS[0] in rows[0]
    return (ATTRIBUTED_MAP_SCHEMA, ATTRIBUTED_MAP_LISTS) if attributed else (MAP_SCHEMA,
                                                                             MAP_LISTS)


def _write_options(schema: pa.Schema, checksum: bool = True) -> dict:
    """zstd; byte-stream split for the float columns (their exponent and high mantissa bytes
    then compress as runs), dictionaries for the rest; a CRC of every page, which
    ``read_table`` verifies, so a flipped bit is an error rather than a wrong number."""
    floats = [f.name for f in schema if "float" in str(f.type)]
    return {"compression": "zstd", "compression_level": 3, "write_statistics": False,
            "use_dictionary": [f.name for f in schema if f.name not in floats],
            "column_encoding": dict.fromkeys(floats, "BYTE_STREAM_SPLIT"),
            "write_page_checksum": checksum}


# --- record <-> rows --------------------------------------------------------------------------

def map_id(record: ScenarioRecord) -> str:
    """A hash of the map's content: equal maps get equal ids whatever their files."""
    digest = hashlib.blake2b(digest_size=16)
    for name in MAP_FIELDS + LANE_ATTRIBUTE_FIELDS:
        if getattr(record, name) is None:
            continue
        value = np.ascontiguousarray(getattr(record, name))
        digest.update(f"{name}{value.dtype}{value.shape}".encode())
        digest.update(value.tobytes())
    return digest.hexdigest()


def scene_row(record: ScenarioRecord, record_map_id: str) -> dict:
    """The scene-table row of ``record``: scalars and one array per list column."""
    track, step = np.nonzero(record.observed)
    states = (record.position[..., 0], record.position[..., 1], record.heading,
              record.velocity[..., 0], record.velocity[..., 1])
    row = {name: getattr(record, name) for name in SCENE_SCALARS if name != "map_id"}
    row.update(map_id=record_map_id, track_id=record.track_id, track_type=record.track_type,
               track_category=record.track_category, obs_track=track, obs_step=step)
    row.update({name: values[track, step] for name, values in zip(STATE_COLUMNS, states,
                                                                   strict=True)})
    return row


def map_row(record: ScenarioRecord, record_map_id: str) -> dict:
    row = {name: getattr(record, name) for name in MAP_FIELDS + LANE_ATTRIBUTE_FIELDS
           if getattr(record, name) is not None}
    row["topology_edge_index"] = row["topology_edge_index"].T
    return {"map_id": record_map_id, **row}


def _list_column(arrays: list[np.ndarray], dtype, shape: tuple[int, ...]) -> pa.Array:
    offsets = np.zeros(len(arrays) + 1, dtype=np.int32)
    np.cumsum([len(a) for a in arrays], out=offsets[1:])
    if dtype is str:
        values = pa.array(np.concatenate(arrays).tolist() if arrays else [], pa.string())
    else:
        flat = np.concatenate([np.asarray(a, dtype).reshape(-1) for a in arrays] or
                              [np.zeros(0, dtype)])
        values = pa.array(flat)
        for size in reversed(shape):
            values = pa.FixedSizeListArray.from_arrays(values, size)
    return pa.ListArray.from_arrays(pa.array(offsets), values)


def write_table(path: Path, rows: list[dict], schema: pa.Schema, lists: dict,
                checksum: bool = True) -> None:
    """Write ``rows`` (dicts of scalars and arrays) as one row group of ``schema``, with page
    CRCs unless ``checksum`` is False (``bench-shards`` measures their cost)."""
    columns = []
    for field in schema:
        values = [row[field.name] for row in rows]
        if field.name in lists:
            columns.append(_list_column(values, *lists[field.name]))
        else:
            columns.append(pa.array(values, field.type))
    table = pa.Table.from_arrays(columns, schema=schema)
    pq.write_table(table, path, row_group_size=max(len(rows), 1),
                   **_write_options(schema, checksum))


# --- reading ----------------------------------------------------------------------------------

@dataclass
class Columns:
    """A shard table decoded to numpy: scalars [rows] and list columns as (offsets [rows + 1],
    values [total, *shape]); ``row(i)`` slices one row's arrays (views)."""

    scalars: dict[str, list]
    lists: dict[str, tuple[np.ndarray, np.ndarray]]

    def row(self, i: int) -> dict[str, object]:
        out: dict[str, object] = {k: v[i] for k, v in self.scalars.items()}
        for name, (offsets, values) in self.lists.items():
            out[name] = values[offsets[i]:offsets[i + 1]]
        return out


def read_table(path: Path, schema: pa.Schema, lists: dict, checksum: bool = True) -> Columns:
    """Decode a shard table written by ``write_table``; raises ValueError if it is not one,
    OSError if a page's CRC does not match (unless ``checksum`` is False; pages written
    without one are read unchecked). A map table may also be attributed
    (``ATTRIBUTED_MAP_SCHEMA``)."""
    table = pq.ParquetFile(path, page_checksum_verification=checksum).read(use_threads=False)
    if schema.equals(MAP_SCHEMA) and table.schema.equals(ATTRIBUTED_MAP_SCHEMA,
                                                         check_metadata=False):
        schema, lists = ATTRIBUTED_MAP_SCHEMA, ATTRIBUTED_MAP_LISTS
    if not table.schema.equals(schema, check_metadata=False):
        raise ValueError(f"{path}: not a shard table of this schema version")
    scalars, arrays = {}, {}
    for field in schema:
        column = table.column(field.name).combine_chunks()
        if field.name not in lists:
            scalars[field.name] = column.to_pylist()
            continue
        dtype, shape = lists[field.name]
        values = column.values
        for _ in shape:
            values = values.values
        if dtype is str:
            flat = np.array(values.to_pylist(), dtype=str)
        else:
            flat = values.to_numpy(zero_copy_only=False).reshape(-1, *shape)
        arrays[field.name] = (column.offsets.to_numpy(), flat)
    return Columns(scalars, arrays)


def record_from_rows(scene: dict, map_arrays: dict[str, np.ndarray], dataset: Dataset
                     ) -> ScenarioRecord:
    """A record of ``dataset`` from its scene row and its map's arrays
    (``map_arrays_from_row``)."""
    values = np.stack([scene[name] for name in STATE_COLUMNS], axis=1)
    return ScenarioRecord(
        scenario_id=scene["scenario_id"], city=scene["city"], num_steps=scene["num_steps"],
        focal_index=scene["focal_index"], av_index=scene["av_index"],
        track_id=scene["track_id"], track_type=scene["track_type"],
        track_category=scene["track_category"],
        **per_step_states(len(scene["track_id"]), scene["obs_track"], scene["obs_step"], values,
                          dataset),
        **map_arrays)


def map_arrays_from_row(row: dict) -> dict[str, np.ndarray]:
    arrays = {name: row[name] for name in MAP_FIELDS + LANE_ATTRIBUTE_FIELDS if name in row}
    arrays["topology_edge_index"] = np.ascontiguousarray(arrays["topology_edge_index"].T,
                                                       dtype=np.int64)
    return arrays

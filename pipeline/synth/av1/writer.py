"""Writing the AV1 world: city maps and sequence CSVs, atomically, and the Dask batch tasks.

``<root>/map_files/`` holds each city's map files (``city.map_file_contents``),
``<root>/{train,val}/data/<seq_id>.csv`` and ``<root>/test_obs/data/<seq_id>.csv`` the
sequences (``pipeline.av1.schema``). Every file is written under a temporary name and renamed
(``pipeline.files.atomic_write``), so a file that exists is complete and a rerun skips
it; an interrupted run leaves at most a hidden ``.<name>.tmp-*``, which nothing reads.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.csv as pa_csv

from pipeline.av1 import schema
from pipeline.files import atomic_write
from pipeline.synth.av1.city import CITY_NAMES, map_file_contents, map_file_names
from pipeline.synth.av1.sequence import generate, seq_id
from pipeline.synth.writer import BatchResult

MAP_DIR = "map_files"
# No quotes anywhere, header included: AV1's files have none, and none of its values needs one.
_CSV_OPTIONS = pa_csv.WriteOptions(include_header=True, quoting_style="none",
                                   quoting_header="none")


def folders() -> tuple[str, ...]:
    """The folders of an AV1 world, relative to its root."""
    return (*(split.folder for split in schema.SPLITS.values()), MAP_DIR)


def sequence_path(root: Path, split: str, index: int) -> Path:
    """Where sequence ``index`` of ``split`` lies."""
    name = f"{seq_id(split, index)}{schema.SEQUENCE_SUFFIX}"
    return schema.SPLITS[split].data_dir(root) / name


def _write_bytes(path: Path, data: bytes) -> None:
    atomic_write(path, lambda tmp: tmp.write_bytes(data))


def write_csv(path: Path, table: pa.Table) -> None:
    """``table`` (``schema.COLUMNS``) as an AV1 CSV at ``path``, atomically."""
    if table.column_names != list(schema.COLUMNS):
        raise ValueError(f"columns {table.column_names} are not AV1's {list(schema.COLUMNS)}")
    path.parent.mkdir(parents=True, exist_ok=True)
    # Fixed options and no timestamps in the file keep reruns byte-identical.
    atomic_write(path, lambda tmp: pa_csv.write_csv(table, tmp, _CSV_OPTIONS))


def write_city_maps(root: str, seed: int) -> BatchResult:
    """Write the map files of every city that are not there yet (a Dask task); ``written``
    and ``skipped`` count cities, a city counting as written when any of its files was."""
    folder = Path(root) / MAP_DIR
    folder.mkdir(parents=True, exist_ok=True)
    written = skipped = 0
    for city in CITY_NAMES:
        if all((folder / name).exists() for name in map_file_names(city)):
            skipped += 1
            continue
        for name, data in map_file_contents(seed, city).items():
            if not (folder / name).exists():
                _write_bytes(folder / name, data)
        written += 1
    return BatchResult(MAP_DIR, written, skipped)


def run_batch(root: str, seed: int, split: str, start: int, stop: int) -> BatchResult:
    """Generate and write sequences ``start .. stop-1`` of ``split`` (a Dask task)."""
    base = Path(root)
    written = skipped = 0
    for index in range(start, stop):
        path = sequence_path(base, split, index)
        if path.exists():
            skipped += 1
            continue
        write_csv(path, generate(seed, split, index).table)
        written += 1
    return BatchResult(split, written, skipped)

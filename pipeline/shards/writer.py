"""One shard task: read a batch of scenarios, encode them, write one shard file atomically.

A shard is an Arrow IPC file (one row per scenario: id, city, encoded scene, the row holding
its encoded map, and the map itself on the first row with that map: scenarios of one log
share it) plus a JSON sidecar holding its part of the manifest. The sidecar is renamed into
place last, so its presence marks a complete shard and a rerun skips exactly the finished ones.
"""

from __future__ import annotations

import json
import os
import uuid
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa

from pipeline.config import get_variant
from pipeline.shards.codec import encode_map, encode_scene
from pipeline.shards.errors import ScenarioError
from pipeline.shards.layout import SCHEMA_VERSION, shard_name
from pipeline.shards.scenario import load_scenario
from pipeline.shards.windows import check_variant

SHARD_SCHEMA = pa.schema([
    ("scenario_id", pa.string()),
    ("city", pa.string()),
    ("record", pa.large_binary()),  # the scene part
    ("map_row", pa.int32()),  # the row whose ``map`` holds this scenario's map part
    ("map", pa.large_binary()),  # null where an earlier row holds the same map
])


@dataclass(frozen=True)
class ShardTask:
    """Which scenarios go into which shard; plain data so it pickles cheaply to workers."""

    split: str
    index: int
    scenario_dirs: tuple[str, ...]
    out_dir: str
    variants: tuple[str, ...]

    @property
    def name(self) -> str:
        return shard_name(self.index)

    @property
    def planned_ids(self) -> list[str]:
        return [Path(d).name for d in self.scenario_dirs]

    @property
    def shard_path(self) -> Path:
        return Path(self.out_dir) / f"{self.name}.arrow"

    @property
    def sidecar_path(self) -> Path:
        return Path(self.out_dir) / f"{self.name}.json"


def read_sidecar(task: ShardTask) -> dict | None:
    """The shard's manifest entry if the shard is complete for this exact plan, else None."""
    try:
        entry = json.loads(task.sidecar_path.read_text())
    except (OSError, ValueError):
        return None
    complete = (
        entry.get("schema_version") == SCHEMA_VERSION
        and entry.get("planned") == task.planned_ids
        and entry.get("variants_checked") == list(task.variants)
        and task.shard_path.is_file()
        and task.shard_path.stat().st_size == entry.get("bytes")
    )
    return entry if complete else None


def _atomic_write(path: Path, write) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _write_arrow(path: Path, columns: dict[str, list]) -> None:
    table = pa.table([pa.array(columns[f.name], f.type) for f in SHARD_SCHEMA],
                     schema=SHARD_SCHEMA)
    with pa.OSFile(str(path), "wb") as sink, pa.ipc.new_file(sink, SHARD_SCHEMA) as writer:
        writer.write_table(table)


def process_shard(task: ShardTask) -> dict:
    """Build the shard of ``task`` unless it is already complete; return its manifest entry."""
    done = read_sidecar(task)
    if done is not None:
        return {**done, "skipped": True}
    columns: dict[str, list] = {f.name: [] for f in SHARD_SCHEMA}
    ids = columns["scenario_id"]
    map_rows: dict[bytes, int] = {}  # encoded map -> its row
    sources: dict[str, dict[str, str]] = {}
    eligible: dict[str, list[int]] = {v: [] for v in task.variants}
    failures: list[dict] = []
    for scenario_dir in map(Path, task.scenario_dirs):
        try:
            record = load_scenario(scenario_dir)
        except ScenarioError as err:
            failures.append({"scenario_id": scenario_dir.name, "file": str(err.path),
                             "reason": err.reason, "variant": None})
            continue
        row = len(ids)
        for name in task.variants:
            variant = get_variant(name)
            try:
                check_variant(record, variant)
            except ScenarioError as err:
                failures.append({"scenario_id": scenario_dir.name, "file": str(err.path),
                                 "reason": err.reason, "variant": name})
            else:
                eligible[name].append(row)
        encoded_map = encode_map(record)
        first = encoded_map not in map_rows
        columns["scenario_id"].append(scenario_dir.name)
        columns["city"].append(record.city)
        columns["record"].append(encode_scene(record))
        columns["map_row"].append(map_rows.setdefault(encoded_map, row))
        columns["map"].append(encoded_map if first else None)
        sources[scenario_dir.name] = record.fingerprints  # of the bytes the loaders read
    _atomic_write(task.shard_path, lambda tmp: _write_arrow(tmp, columns))
    entry = {
        "schema_version": SCHEMA_VERSION,
        "split": task.split,
        "name": task.name,
        "file": task.shard_path.name,
        "bytes": task.shard_path.stat().st_size,
        "planned": task.planned_ids,
        "variants_checked": list(task.variants),
        "scenarios": ids,
        "sources": sources,
        "windows": eligible,
        "failures": failures,
    }
    _atomic_write(task.sidecar_path,
                  lambda tmp: tmp.write_text(json.dumps(entry, indent=1, sort_keys=True)))
    return {**entry, "skipped": False}

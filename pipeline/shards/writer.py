"""One shard task: read a batch of scenarios, write one shard (two Parquet tables) atomically.

A shard is its scene table ``shard-NNNNN.parquet`` (one row per scenario), its map table
``maps-NNNNN.parquet`` (one row per distinct map; ``pipeline.shards.schema``) and a JSON
sidecar holding its part of the manifest. Each file is written under a temporary name and
renamed; the sidecar is renamed into place last, so its presence marks a complete shard and
a rerun skips exactly the finished ones.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from model.variant import get_variant
from pipeline.cluster import path_tag
from pipeline.errors import ScenarioError
from pipeline.files import atomic_write
from pipeline.shards import schema
from pipeline.shards.layout import SCHEMA_VERSION, SELECT_SPLIT, shard_name
from pipeline.shards.sources import Source
from pipeline.shards.windows import check_variant


@dataclass(frozen=True)
class ShardTask:
    """Which scenarios go into which shard; plain data so it pickles cheaply to workers."""

    split: str
    index: int
    scenario_dirs: tuple[str, ...]  # AV2 scenario folders, or AV1 sequence CSVs
    out_dir: str
    variants: tuple[str, ...]
    source: Source

    @property
    def name(self) -> str:
        return shard_name(self.index)

    @property
    def key(self) -> str:
        """Its Dask task key: what the dashboard and ``bench-soak``'s timeline show (the
        output folder is in it, as in the cache's)."""
        return f"shard-{self.split}-{self.name}-{path_tag(self.out_dir)}"

    @property
    def planned_ids(self) -> list[str]:
        return [self.source.scenario_id(Path(d)) for d in self.scenario_dirs]

    @property
    def shard_path(self) -> Path:
        return Path(self.out_dir) / f"{self.name}.parquet"

    @property
    def maps_path(self) -> Path:
        return Path(self.out_dir) / f"{self.name.replace('shard', 'maps')}.parquet"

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
        and all(path.is_file() and path.stat().st_size == entry.get("bytes", {}).get(kind)
                for kind, path in (("scenes", task.shard_path), ("maps", task.maps_path)))
    )
    return entry if complete else None


def process_shard(task: ShardTask) -> dict:
    """Build the shard of ``task`` unless it is already complete; return its manifest entry."""
    done = read_sidecar(task)
    if done is not None:
        return {**done, "skipped": True}
    scenes: list[dict] = []
    ids: list[str] = []
    maps: dict[str, dict] = {}  # map id -> its row, in order of first use
    sources: dict[str, dict[str, str]] = {}
    eligible: dict[str, list[int]] = {v: [] for v in task.variants}
    failures: list[dict] = []
    # A select split is carved out of train: its files are train's.
    source_split = "train" if task.split == SELECT_SPLIT else task.split
    for scenario_dir, scenario_id in zip(map(Path, task.scenario_dirs), task.planned_ids,
                                         strict=True):
        try:
            record = task.source.load(scenario_dir, source_split)
        except ScenarioError as err:
            failures.append({"scenario_id": scenario_id, "file": str(err.path),
                             "reason": err.reason, "variant": None})
            continue
        for name in task.variants:
            try:
                check_variant(record, get_variant(name))
            except ScenarioError as err:
                failures.append({"scenario_id": scenario_id, "file": str(err.path),
                                 "reason": err.reason, "variant": name})
            else:
                eligible[name].append(len(scenes))
        key = schema.map_id(record)
        if key not in maps:
            maps[key] = schema.map_row(record, key)
        scenes.append(schema.scene_row(record, key))
        ids.append(scenario_id)
        sources[scenario_id] = record.fingerprints  # of the bytes the loaders read
    atomic_write(task.shard_path, lambda tmp: schema.write_table(
        tmp, scenes, schema.SCENE_SCHEMA, schema.SCENE_LISTS))
    map_rows = list(maps.values())
    atomic_write(task.maps_path, lambda tmp: schema.write_table(
        tmp, map_rows, *schema.map_table_format(map_rows)))
    entry = {
        "schema_version": SCHEMA_VERSION,
        "split": task.split,
        "name": task.name,
        "file": task.shard_path.name,
        "maps_file": task.maps_path.name,
        "bytes": {"scenes": task.shard_path.stat().st_size,
                  "maps": task.maps_path.stat().st_size},
        "planned": task.planned_ids,
        "variants_checked": list(task.variants),
        "scenarios": ids,
        "sources": sources,
        "windows": eligible,
        "failures": failures,
    }
    atomic_write(task.sidecar_path,
                 lambda tmp: tmp.write_text(json.dumps(entry, indent=1, sort_keys=True)))
    return {**entry, "skipped": False}

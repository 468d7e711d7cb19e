"""Where things live: the AV2 folder layout and the shard folder layout."""

from __future__ import annotations

from pathlib import Path

SPLITS: tuple[str, ...] = ("train", "val", "test")
SCHEMA_VERSION = 3  # 3: Parquet scene and map tables (pipeline.shards.schema)


def list_scenarios(split_dir: Path) -> list[Path]:
    """Scenario folders of one split, sorted by id so that shard contents are deterministic."""
    return sorted(p for p in split_dir.iterdir() if p.is_dir() and not p.name.startswith("."))


def present_splits(root: Path, wanted: tuple[str, ...] = SPLITS) -> list[str]:
    """The splits of ``wanted`` that exist under ``root`` (a user may have only val)."""
    return [s for s in wanted if (root / s).is_dir()]


def shard_name(index: int) -> str:
    return f"shard-{index:05d}"

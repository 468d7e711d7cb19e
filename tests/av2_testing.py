"""Test helpers: AV2 folders built from the real fixtures in ../shared (read in place)."""

from __future__ import annotations

import shutil
import uuid
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / ".." / "shared" / "av2-fixtures" / "val"


def copy_scenario(src: Path, dst_split: Path, new_id: str) -> Path:
    """A fixture under a new scenario id (parquet column and file names rewritten)."""
    old = src.name
    out = dst_split / new_id
    out.mkdir(parents=True)
    table = pq.read_table(src / f"scenario_{old}.parquet")
    column = table.schema.get_field_index("scenario_id")
    table = table.set_column(column, "scenario_id", pa.array([new_id] * len(table)))
    pq.write_table(table, out / f"scenario_{new_id}.parquet")
    shutil.copy(src / f"log_map_archive_{old}.json", out / f"log_map_archive_{new_id}.json")
    return out


def replicate_fixtures(split_dir: Path, copies: int, tag: str = "") -> list[str]:
    """``copies`` replicas of each real fixture under ``split_dir``; returns the new ids."""
    ids = []
    for i in range(copies):
        for fixture in sorted(FIXTURES.iterdir()):
            new_id = str(uuid.uuid5(uuid.NAMESPACE_URL, f"{fixture.name}/{tag}{i}"))
            copy_scenario(fixture, split_dir, new_id)
            ids.append(new_id)
    return ids


def train_val_shards(base: Path) -> Path:
    """Shards under ``base`` of a train and a val split, one replica of each fixture each."""
    from pipeline.cli import main

    replicate_fixtures(base / "av2" / "train", copies=1, tag="train")
    replicate_fixtures(base / "av2" / "val", copies=1, tag="val")
    assert main(["shards", "--root", str(base / "av2"), "--out", str(base / "shards"),
                 "--workers", "1"]) == 0
    return base / "shards"


def tiny_base_config(variant):
    """The ``small`` base with narrower layers and shorter radii, for tests that run many windows.

    On two CPU cores ``small`` needs seconds per window; this one about 0.2 s. The decoder
    radii stay below the scenes' extent, so the cache's radius pruning is exercised.
    """
    import dataclasses

    from model.qcnet.config import QCNetConfig

    return dataclasses.replace(
        QCNetConfig.for_variant(variant, "small"), hidden_dim=16, num_freq_bands=4,
        num_heads=2, head_dim=8, pl2pl_radius=20, pl2a_radius=10, a2a_radius=10, time_span=3,
        pl2m_radius=30, a2m_radius=30, num_t2m_steps=10)

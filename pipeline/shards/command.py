"""``tempens shards``: AV2 scenarios (or AV1 sequences) -> grouped shard files + a manifest per
split, on Dask."""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

import polars as pl
from distributed import as_completed
from tqdm import tqdm

from model.errors import InputError
from model.variant import Dataset, dataset_variants
from pipeline.cluster import ClusterSpec, add_cluster_arguments, dask_client
from pipeline.errors import check_losses
from pipeline.files import atomic_write
from pipeline.options import add_format, data_path, synth_root
from pipeline.shards.layout import SCHEMA_VERSION, SELECT_SPLIT, SPLITS, carve
from pipeline.shards.sources import AV1_SPLIT_FOLDERS, Source, get_source
from pipeline.shards.writer import ShardTask, process_shard

_LISTED = 10  # failures printed one by one


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_format(parser, "dataset of --root: av2 (train/ val/ test/ of scenario folders) or av1 "
                       "(train/data/ val/data/ test_obs/data/ of sequence CSVs)")
    parser.add_argument("--root", type=Path, default=None,
                        help="the dataset's folder (default: <data>/av2-synth, or "
                             "<data>/av1-synth with --format av1)")
    parser.add_argument("--map-dir", type=Path, default=None,
                        help="AV1's city maps, argoverse-api's map_files/ (default: "
                             "<root>/map_files)")
    parser.add_argument("--out", type=Path, default=data_path("shards"))
    parser.add_argument("--splits", nargs="+", default=list(SPLITS), choices=SPLITS,
                        help="splits to convert (those missing under --root are skipped)")
    parser.add_argument("--batch-size", type=int, default=256,
                        help="scenarios per shard (one Dask task each)")
    parser.add_argument("--limit", type=int, default=None,
                        help="convert only the first N scenarios of each split (sorted by id)")
    parser.add_argument("--select-fraction", type=float, default=0.0,
                        help=f"carve this share of train (by a hash of the scenario id) into "
                             f"a '{SELECT_SPLIT}' split for checkpoint selection, apart from "
                             "val (default 0: none)")
    parser.add_argument("--strict", action="store_true",
                        help="exit non-zero if any scenario was skipped")
    add_cluster_arguments(parser)


def variants_for(split: str, dataset: Dataset) -> tuple[str, ...]:
    """The dataset's variants whose windows exist for a split: those needing the future
    skip test."""
    return tuple(v.name for v in dataset_variants(dataset)
                 if split != "test" or not v.needs_future)


def plan(source: Source, out: Path, splits: list[str], batch_size: int,
         limit: int | None = None, select_fraction: float = 0.0) -> list[ShardTask]:
    """Deterministic shard plan: each split's scenarios sorted by id, cut into batches. With
    ``select_fraction`` train's first ``limit`` scenarios are divided into the train and
    select splits (``layout.carve``)."""
    if batch_size < 1:
        raise ValueError(f"--batch-size must be positive, got {batch_size}")
    tasks = []
    for split in splits:
        groups = {split: source.list(split)[:limit]}
        if split == "train" and select_fraction:
            groups["train"], groups[SELECT_SPLIT] = carve(groups["train"], select_fraction,
                                                          source.scenario_id)
        for name, dirs in groups.items():
            for index, start in enumerate(range(0, len(dirs), batch_size)):
                tasks.append(ShardTask(name, index, tuple(map(str, dirs[start:start + batch_size])),
                                       str(out / name), variants_for(name, source.dataset),
                                       source))
    return tasks


def manifest_fingerprint(entries: list[dict]) -> str:
    """Hash of everything that determines the shards' content: schema, ids, source files."""
    digest = hashlib.sha256(f"schema={SCHEMA_VERSION}".encode())
    for entry in entries:
        digest.update(json.dumps([entry["scenarios"], entry["sources"], entry["windows"]],
                                 sort_keys=True).encode())
    return digest.hexdigest()


def write_manifest(split_dir: Path, split: str, entries: list[dict], dataset: Dataset,
                   carved: dict | None = None) -> dict:
    """Gather the shards' sidecars into ``<split>/manifest.json`` (atomically). ``carved``
    records a select split's origin (on both it and train)."""
    entries = sorted(entries, key=lambda e: e["name"])
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "dataset": dataset.name,
        "split": split,
        "carved": carved,
        "fingerprint": manifest_fingerprint(entries),
        "num_scenarios": sum(len(e["scenarios"]) for e in entries),
        "windows": {v: sum(len(e["windows"].get(v, [])) for e in entries)
                    for v in variants_for(split, dataset)},
        "shards": [{k: e[k] for k in ("name", "file", "maps_file", "bytes", "scenarios",
                                      "sources", "windows")} for e in entries],
        "failures": [dict(f, shard=e["name"]) for e in entries for f in e["failures"]],
    }
    atomic_write(split_dir / "failures.parquet",
                 lambda tmp: failure_table(manifest["failures"]).write_parquet(tmp))
    atomic_write(split_dir / "manifest.json",
                 lambda tmp: tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True)))
    return manifest


def failure_table(failures: list[dict]) -> pl.DataFrame:
    """The skipped scenarios and variant exclusions, one row each (``failures.parquet``)."""
    return pl.DataFrame(failures, schema={"shard": pl.String, "scenario_id": pl.String,
                                          "variant": pl.String, "file": pl.String,
                                          "reason": pl.String})


@dataclass(frozen=True)
class ShardSpec:
    """What ``build_shards`` converts: the dataset's folder, the shard root, and how."""

    root: Path
    out: Path
    splits: tuple[str, ...] = SPLITS
    batch_size: int = 256  # scenarios per shard (one Dask task each)
    limit: int | None = None  # the first N scenarios of each split
    select_fraction: float = 0.0  # share of train carved into the select split
    cluster: ClusterSpec = ClusterSpec()
    format: str = "av2"  # "av1": AV1 sequence CSVs and city maps
    map_dir: Path | None = None  # AV1's city maps (None: <root>/map_files)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ShardSpec:
        root = args.root if args.root is not None else synth_root(args.format)
        return cls(root, args.out, tuple(args.splits), args.batch_size, args.limit,
                   args.select_fraction, ClusterSpec.from_args(args), args.format,
                   args.map_dir)


def run(args: argparse.Namespace) -> int:
    failures = build_shards(ShardSpec.from_args(args))
    return 1 if args.strict and failures else 0


def build_shards(spec: ShardSpec) -> list[dict]:
    """Convert ``spec.root``'s present splits into shards and manifests under ``spec.out``;
    -> the skipped scenarios and variant exclusions (also in each split's manifest)."""
    started = time.perf_counter()
    source = get_source(spec.format, spec.root, spec.map_dir)
    splits = source.present_splits(spec.splits)
    if not splits:
        folders = (", ".join(f"{AV1_SPLIT_FOLDERS[s]}/data" for s in spec.splits)
                   if spec.format == "av1" else ", ".join(spec.splits))
        raise InputError(f"no split folder ({folders}) under {spec.root}")
    if spec.format == "av1" and not Path(source.av1_map_dir).is_dir():
        raise InputError(f"{source.av1_map_dir}: no AV1 map folder (argoverse-api's "
                         "map_files/; give it with --map-dir)")
    if not 0.0 <= spec.select_fraction < 1.0:
        raise InputError(f"--select-fraction must be in [0, 1), got {spec.select_fraction}")
    tasks = plan(source, spec.out, splits, spec.batch_size, spec.limit, spec.select_fraction)
    if spec.select_fraction and "train" in splits:
        splits.insert(splits.index("train") + 1, SELECT_SPLIT)
    for split in splits:
        split_dir = spec.out / split
        split_dir.mkdir(parents=True, exist_ok=True)
        for stale in split_dir.glob(".*.tmp*"):  # left by a killed run
            stale.unlink()
    entries: dict[str, list[dict]] = {s: [] for s in splits}
    total = sum(len(t.scenario_dirs) for t in tasks)
    with dask_client(spec.cluster) as client, \
            tqdm(total=total, unit="scenario", desc="shards") as bar:
        futures = client.map(process_shard, tasks, key=[t.key for t in tasks], retries=2)
        for future in as_completed(futures):
            entry = future.result()
            entries[entry["split"]].append(entry)
            bar.update(len(entry["planned"]))
            future.release()
    carved = ({"from": "train", "into": SELECT_SPLIT, "fraction": spec.select_fraction}
              if SELECT_SPLIT in splits else None)
    done = [e for split in splits for e in entries[split]]
    skipped = [f for e in done for f in e["failures"] if f["variant"] is None]
    planned = sum(len(e["planned"]) for e in done)
    # Before any manifest: a split of no scenarios must not look converted.
    example = (f"{skipped[0]['scenario_id']} ({skipped[0]['file']}: {skipped[0]['reason']})"
               if skipped else "")
    lost = check_losses(len(skipped), planned, example)
    manifests = [write_manifest(spec.out / s, s, entries[s], source.dataset,
                                carved if s in ("train", SELECT_SPLIT) else None)
                 for s in splits]
    n_ok = sum(m["num_scenarios"] for m in manifests)
    failures = [f for m in manifests for f in m["failures"]]
    n_skipped = sum(1 for f in failures if f["variant"] is None)
    for f in failures[:_LISTED]:
        scope = f"variant {f['variant']}" if f["variant"] else "scenario"
        print(f"  skipped {scope} {f['scenario_id']}: {f['file']}: {f['reason']}")
    if len(failures) > _LISTED:  # a real dataset's list would scroll away: count the reasons
        print(f"  ... {len(failures) - _LISTED} more in each split's failures.parquet; by reason "
              "(ids and numbers as #):")
        counts = (failure_table(failures)
                  .with_columns(pl.col("reason").str.replace_all(r"[0-9a-f-]{8,}|\d+", "#"))
                  .group_by("variant", "reason").len().sort("len"))
        for variant, reason, count in counts.iter_rows():
            print(f"  {count:6d} x {f'variant {variant}' if variant else 'scenario'}: {reason}")
    print(f"shards: {n_ok + n_skipped} scenarios -> {len(tasks)} shards, {n_skipped} skipped, "
          f"{len(failures) - n_skipped} variant exclusions{lost} "
          f"({time.perf_counter() - started:.1f} s) -> {spec.out}")
    return failures


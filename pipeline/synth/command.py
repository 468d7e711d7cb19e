"""``tempens synth``: generate the synthetic AV2 (or AV1) world on Dask.

Writes ``<out>/{train,val,test}/<scenario_id>/`` in the AV2 motion-forecasting layout, or with
``--format av1`` ``<out>/{train,val,test_obs}/data/<seq_id>.csv`` and ``<out>/map_files/`` in
AV1's (``pipeline.synth.av1``), and ``<out>/synth.json`` with the generation parameters.
Rerunning with the same parameters resumes (finished scenarios are skipped); other parameters
on an existing output are refused, except that ``--grow`` extends a world of the same seed to
larger counts: the new scenarios are those of the new indices, the existing ones stay.
``--world`` and its per-field options (``pipeline.synth.params``) set the behaviour, tracker
and density of an AV2 world; ``synth.json`` records them unless they are the default world's.

Default size: 4000 training scenarios, enough for the small base model of the training stage,
plus 500 validation and 500 test scenarios; at about 25 scenarios/s on two cores that takes a
few minutes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from distributed import as_completed
from tqdm import tqdm

from pipeline.cluster import ClusterSpec, add_cluster_arguments, dask_client
from pipeline.options import add_format, synth_root
from pipeline.synth.av1 import sequence as av1_sequence
from pipeline.synth.av1 import writer as av1_writer
from pipeline.synth.params import (
    DEFAULT_WORLD,
    WorldParams,
    add_world_arguments,
    world_from_args,
)
from pipeline.synth.scenario import SPLITS
from pipeline.synth.writer import BatchResult, run_batch

#: Bump when the generator changes what it writes for a given seed.
SYNTH_VERSION = 1
DEFAULT_COUNTS = {"train": 4000, "val": 500, "test": 500}


@dataclass(frozen=True)
class WorldFormat:
    """What differs between the worlds of the two formats."""

    record: str  # synth.json's "format"
    splits: tuple[str, ...]  # the splits the --train, --val, --test counts are for
    folders: tuple[str, ...]  # created under the root, relative to it
    unit: str  # what one file set is called in the summary
    batch: Callable[..., BatchResult]  # (root, seed, split, start, stop[, world])


FORMATS: dict[str, WorldFormat] = {
    "av2": WorldFormat("av2-motion-forecasting", SPLITS, SPLITS, "scenarios", run_batch),
    "av1": WorldFormat("av1-motion-forecasting", av1_sequence.SPLITS, av1_writer.folders(),
                       "sequences", av1_writer.run_batch),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_format(parser, "file format of the world: av2 (scenario parquet and map JSON per "
                       "scenario) or av1 (sequence CSVs and one map per city; --test counts "
                       "test_obs sequences)")
    parser.add_argument("--out", type=Path, default=None,
                        help="output root (default: <data>/av2-synth, or <data>/av1-synth "
                             "with --format av1)")
    for split in SPLITS:
        av1_split = "test_obs" if split == "test" else split
        parser.add_argument(f"--{split}", type=int, default=DEFAULT_COUNTS[split],
                            help=f"{split} scenarios, or {av1_split} sequences with --format "
                                 f"av1 (default: {DEFAULT_COUNTS[split]})")
    parser.add_argument("--seed", type=int, default=2024, help="world seed (default: 2024)")
    parser.add_argument("--batch-size", type=int, default=50,
                        help="scenarios per Dask task (default: 50)")
    parser.add_argument("--grow", action="store_true",
                        help="extend an existing world of the same seed to counts no smaller "
                             "than its own (the scenarios at the new indices are added)")
    add_world_arguments(parser)
    add_cluster_arguments(parser)


def parameters(seed: int, counts: dict[str, int], format: str = "av2",
               world: WorldParams = DEFAULT_WORLD) -> dict:
    """What ``synth.json`` records (``counts`` by the format's split names); an existing
    output must match it exactly. The default world's record has no ``world``, so the
    worlds made before it had parameters resume unchanged."""
    record = {"format": FORMATS[format].record, "generator": "tempens synth",
              "version": SYNTH_VERSION, "seed": seed, "counts": counts}
    if not world.is_default:
        record["world"] = world.record()
    return record


def grows(found: dict, wanted: dict) -> bool:
    """Whether ``wanted`` is ``found``'s world with no split smaller (``synth --grow``)."""
    same = all(found.get(k) == wanted[k] for k in wanted if k != "counts")
    counts = found.get("counts", {})
    return same and set(counts) == set(wanted["counts"]) and all(
        wanted["counts"][s] >= n for s, n in counts.items())


def world_difference(found: dict | None, wanted: dict | None) -> str:
    """The first world parameters that differ between two ``synth.json`` records."""
    flat = [{f"{group}.{k}": v for group, values in (record or {}).items()
             for k, v in values.items()} for record in (found, wanted)]
    default = {f"{group}.{k}": v for group, values in DEFAULT_WORLD.record().items()
               for k, v in values.items()}
    keys = [k for k in default if flat[0].get(k, default[k]) != flat[1].get(k, default[k])]
    return ", ".join(f"{k} {flat[0].get(k, default[k])} there, {flat[1].get(k, default[k])} "
                     f"asked" for k in keys[:3])


def prepare_output(out: Path, seed: int, counts: dict[str, int], format: str = "av2",
                   grow: bool = False, world: WorldParams = DEFAULT_WORLD) -> None:
    """Check the arguments and the output root, then record the parameters.

    Raises ValueError before anything is written when the counts or seed are invalid, the
    root is not writable, or it holds something other than this very generation (with
    ``grow``: than this generation or a smaller one of the same seed, whose record then
    takes the new counts).
    """
    for split, count in counts.items():
        if count < 0:
            raise ValueError(f"--{split} must be >= 0, got {count}")
    if seed < 0:
        raise ValueError(f"--seed must be >= 0, got {seed}")
    if format != "av2" and not world.is_default:
        raise ValueError("--world and its options apply to --format av2 only")
    wanted = parameters(seed, counts, format, world)
    record = out / "synth.json"
    grown = False
    if out.exists():
        if not out.is_dir():
            raise ValueError(f"{out} exists and is not a directory")
        if record.exists():
            found = json.loads(record.read_text())
            if grow and found != wanted and grows(found, wanted):
                found, grown = wanted, True  # the record is rewritten below
            if found != wanted and found.get("world") != wanted.get("world"):
                raise ValueError(
                    f"{out} holds a world of other parameters (synth.json's \"world\": "
                    f"{world_difference(found.get('world'), wanted.get('world'))}); remove it "
                    f"or choose another --out")
            if found != wanted:
                raise ValueError(
                    f"{out} holds a world generated with seed {found.get('seed')}, counts "
                    f"{found.get('counts')} ({found.get('format')}, generator version "
                    f"{found.get('version')}), not seed {seed}, counts {counts} "
                    f"({wanted['format']}, version {SYNTH_VERSION}); remove it or choose "
                    f"another --out{'' if grow else ' (--grow extends it to larger counts)'}")
        elif any(out.iterdir()):
            raise ValueError(f"{out} is not empty and holds no synth.json; choose another --out")
    existing = next(p for p in (out, *out.parents) if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"cannot write to {out}: {existing} is not a writable directory")
    inside = [out / folder for folder in FORMATS[format].folders]
    inside += [parent for folder in inside for parent in folder.parents
               if out in parent.parents]  # train/ of train/data
    created = [p for p in (*inside, out, *out.parents) if not p.exists()]
    try:
        for folder in FORMATS[format].folders:
            (out / folder).mkdir(parents=True, exist_ok=True)
        if grown or not record.exists():  # a resumed world keeps its record untouched
            tmp = out / ".synth.json.tmp"
            tmp.write_text(json.dumps(wanted, indent=2, sort_keys=True) + "\n")
            os.replace(tmp, record)
    except OSError as error:
        for path in sorted(created, key=lambda p: -len(p.parts)):  # undo, deepest first
            if path.is_dir() and not any(path.iterdir()):
                path.rmdir()
        raise ValueError(f"cannot write to {out}: {error}") from error


@dataclass(frozen=True)
class SynthSpec:
    """A synthetic world: its root, seed and split sizes (a scenario is a function of seed,
    split and index, so two worlds with one seed share scenarios)."""

    out: Path
    seed: int = 2024
    train: int = DEFAULT_COUNTS["train"]
    val: int = DEFAULT_COUNTS["val"]
    test: int = DEFAULT_COUNTS["test"]
    batch_size: int = 50  # scenarios per Dask task
    format: str = "av2"  # a key of FORMATS; with "av1", test counts test_obs sequences
    cluster: ClusterSpec = ClusterSpec()
    grow: bool = False  # extend a smaller world of the same seed
    world: WorldParams = DEFAULT_WORLD  # behaviour, tracker and density (AV2 only)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> SynthSpec:
        out = args.out if args.out is not None else synth_root(args.format)
        return cls(out, args.seed, *(getattr(args, s) for s in SPLITS), args.batch_size,
                   args.format, ClusterSpec.from_args(args), args.grow, world_from_args(args))


def run(args: argparse.Namespace) -> int:
    try:
        generate(SynthSpec.from_args(args))
    except ValueError as error:
        print(f"tempens synth: error: {error}", file=sys.stderr)
        return 2
    return 0


def generate(spec: SynthSpec) -> None:
    """Write the world under ``spec.out`` (resuming one of the same parameters)."""
    if spec.format not in FORMATS:
        raise ValueError(f"--format must be one of {', '.join(FORMATS)}, got {spec.format!r}")
    world = FORMATS[spec.format]
    counts = {split: getattr(spec, option)
              for split, option in zip(world.splits, SPLITS, strict=True)}
    if spec.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {spec.batch_size}")
    prepare_output(spec.out, spec.seed, counts, spec.format, spec.grow, spec.world)
    total = sum(counts.values())
    started = time.perf_counter()
    written = skipped = 0
    maps_text = ""
    with dask_client(spec.cluster) as client:
        # AV1's city maps are one task beside the sequences: they share no files.
        maps = (client.submit(av1_writer.write_city_maps, str(spec.out), spec.seed, pure=False)
                if spec.format == "av1" else None)
        params = () if spec.world.is_default else (spec.world,)  # AV1's task takes none
        futures = [client.submit(world.batch, str(spec.out), spec.seed, split, start,
                                 min(start + spec.batch_size, count), *params, pure=False)
                   for split, count in counts.items()
                   for start in range(0, count, spec.batch_size)]
        with tqdm(total=total, unit=world.unit[:-1], desc="synth", file=sys.stderr) as bar:
            for future in as_completed(futures):
                result = future.result()
                written += result.written
                skipped += result.skipped
                bar.update(result.written + result.skipped)
        if maps is not None:
            cities = maps.result()
            there = f", {cities.skipped} already there" if cities.skipped else ""
            maps_text = f"; {cities.written + cities.skipped} city maps{there}"
    elapsed = time.perf_counter() - started
    split_text = ", ".join(f"{split} {count}" for split, count in counts.items())
    resumed = f", {skipped} already there" if skipped else ""
    unit = world.unit
    print(f"synth: {total} {unit} ({split_text}{maps_text}) in {elapsed:.1f} s, "
          f"{written / max(elapsed, 1e-9):.1f} {unit}/s{resumed} -> {spec.out}")

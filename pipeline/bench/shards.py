"""``tempens bench-shards``: per-scenario cost of shard preprocessing on one core.

Per scenario, what ``tempens shards`` does: ``load_scenario`` + ``check_variant`` for both
variants (the window index) + ``encode`` (the map hash and the scene and map rows; the
Parquet write, shared by a shard's 256 scenarios, is timed in the shard task below).
Apart: cutting every window of both variants (10 frames each) from the record, which the
readers do, and the reader's path (decoding the scenario written as a one-scenario shard,
the record, its map features and the same windows). Against av2's own loaders
(``load_argoverse_scenario_parquet`` + ``ArgoverseStaticMap.from_json``) timed in the same
run. Also bytes per scenario (encoded) against the raw files, and the wall time projected for
the whole AV2 dataset. The scenarios are the four real fixtures, each processed ``--repeat``
times round-robin. Times are this thread's CPU time (wall time counts the waits when other
processes share the core); per-fixture times are medians (``ours_min_ms``: sums of the
per-stage minima, what an unshared core gives), the summary averages them over fixtures.

Then, on one shard of the fixtures written by ``process_shard``: its bytes on disk per
scenario (scene and map tables, sidecar and manifest; the three ``pit`` fixtures share one
map, which the shard stores once) and ``WindowDataset.__getitem__`` per window, in order
and shuffled (within the shard: the reader decodes a shard at a time), each pass from a
fresh dataset. And the first scenario of a fresh process (imports included): what a new Dask
worker pays before its first result.
Then a whole shard task end to end (``process_shard`` over ``--pipeline-copies`` fixture
replicas: the stages above plus the source fingerprints and the shard write, without the
reader-side work interleaved). Last, the memory of a shard conversion as the dataset
grows: ``tempens shards`` on a LocalCluster of one worker process, for ``--memory-sizes``
scenarios (fixtures replicated by symlinks under new ids), and the worker's peak RSS for
each.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import random
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import pyarrow.parquet as pq
import torch
from av2.datasets.motion_forecasting.scenario_serialization import (
    load_argoverse_scenario_parquet,
)
from av2.map.map_api import ArgoverseStaticMap

from model.variant import AV2, V40_70, V50_60
from pipeline.bench.harness import (
    AV2_SPLIT_SCENARIOS,
    AV2_VAL,
    REPO,
    THREAD_CPU,
    Host,
    add_out,
    high_water_mib,
    load_average,
    print_summary,
    rss_mib,
    timed,
    write_result,
)
from pipeline.cluster import ClusterSpec
from pipeline.shards import schema
from pipeline.shards.scenario import ScenarioRecord, load_scenario, scenario_paths
from pipeline.shards.windows import check_variant, cut_window

DEFAULT_FIXTURES = AV2_VAL
AV2_SCENARIOS = sum(AV2_SPLIT_SCENARIOS.values())  # train + val + test
TARGET_MS = 10.0
TARGET_BYTES = 150_000
_VARIANTS = (V50_60, V40_70)
_SHARDS_STAGES = ("load", "check", "encode")  # what `tempens shards` does per scenario


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--fixtures", type=Path, default=DEFAULT_FIXTURES,
                        help="folder of AV2 scenario folders (default: the shared fixtures)")
    parser.add_argument("--repeat", type=int, default=30,
                        help="passes over the scenarios for our pipeline")
    parser.add_argument("--av2-repeat", type=int, default=5,
                        help="passes over the scenarios for av2's loaders")
    parser.add_argument("--cores", type=int, default=16, help="cores of the projected run")
    parser.add_argument("--reader-repeat", type=int, default=10,
                        help="passes over the shard's windows for the reader timing")
    parser.add_argument("--pipeline-copies", type=int, default=200,
                        help="scenarios (fixture replicas) of the timed shard task")
    parser.add_argument("--pipeline-passes", type=int, default=3,
                        help="timed shard tasks (the median is reported)")
    parser.add_argument("--memory-sizes", type=int, nargs="*", default=[256, 1024, 4096],
                        help="dataset sizes (scenarios) of the memory runs, by default 1, 4 and "
                             "16 full shards; none to skip them")
    parser.add_argument("--batch-size", type=int, default=256,
                        help="scenarios per shard in the memory runs (as `tempens shards`)")
    add_out(parser, "shards")


def _windows(record: ScenarioRecord) -> None:
    for variant in _VARIANTS:
        for step in variant.frame_steps:
            cut_window(record, variant.num_historical_steps, variant.num_future_steps, step)


def _rows(record: ScenarioRecord) -> tuple[dict, dict]:
    key = schema.map_id(record)
    return schema.scene_row(record, key), schema.map_row(record, key)


def _write(folder: Path, rows: tuple[dict, dict], checksum: bool = True) -> int:
    """The rows as a one-scenario shard under ``folder``; returns its bytes."""
    schema.write_table(folder / "s.parquet", [rows[0]], schema.SCENE_SCHEMA, schema.SCENE_LISTS,
                       checksum)
    schema.write_table(folder / "m.parquet", [rows[1]], schema.MAP_SCHEMA, schema.MAP_LISTS,
                       checksum)
    return sum((folder / name).stat().st_size for name in ("s.parquet", "m.parquet"))


def _read(folder: Path, checksum: bool = True) -> ScenarioRecord:
    """The record of a one-scenario shard, with its map features built (as the reader does)."""
    scenes = schema.read_table(folder / "s.parquet", schema.SCENE_SCHEMA, schema.SCENE_LISTS,
                               checksum)
    maps = schema.read_table(folder / "m.parquet", schema.MAP_SCHEMA, schema.MAP_LISTS, checksum)
    record = schema.record_from_rows(scenes.row(0), schema.map_arrays_from_row(maps.row(0)),
                                     AV2)
    record.map_features  # noqa: B018 (the cached property: built once per map)
    return record


def _fresh_process(folder: Path) -> float:
    """Wall seconds of a new Python process that imports the shard code and converts one
    scenario (what a new Dask worker pays before its first result)."""
    code = ("import sys, tempfile; from pipeline.shards.writer import ShardTask, process_shard; "
            "d = tempfile.mkdtemp(); "
            "from pipeline.shards.sources import get_source; "
            "process_shard(ShardTask('val', 0, (sys.argv[1],), d, ('50_60', '40_70'), "
            "get_source('av2', '.')))")
    return timed(lambda: subprocess.run([sys.executable, "-c", code, str(folder)], check=True,
                                        cwd=REPO))[1]


def _cpu_seconds(fn: Callable[[], object]) -> float:
    """This thread's CPU seconds in ``fn``: unlike wall time, not inflated by other
    processes sharing the core (the benchmark machine is shared)."""
    return timed(fn, THREAD_CPU)[1]


def _pin_one_core() -> int | None:
    """Run on a single core (the measurement is per core); returns it, None if unsupported."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    return core


def _disk_and_reader(folders: list[Path], repeat: int) -> dict:
    """Bytes on disk per scenario of one shard of ``folders``, and reader CPU time per window."""
    # Imported here, after the timings above: torch and Dask's many objects would slow the
    # garbage collector that av2's object-per-point loaders keep running.
    from pipeline.shards import command
    from pipeline.shards.reader import WindowDataset
    from pipeline.shards.sources import get_source
    from pipeline.shards.writer import ShardTask, process_shard

    with tempfile.TemporaryDirectory() as tmp:
        split_dir = Path(tmp) / "val"
        split_dir.mkdir()
        task = ShardTask("val", 0, tuple(map(str, folders)), str(split_dir),
                         command.variants_for("val", AV2), get_source("av2", tmp))
        entry = process_shard(task)
        command.write_manifest(split_dir, "val", [entry], AV2)
        files = {"scenes": task.shard_path, "maps": task.maps_path, "sidecar": task.sidecar_path,
                 "manifest": split_dir / "manifest.json"}
        sizes = {name: path.stat().st_size for name, path in files.items()}
        maps = pq.read_metadata(task.maps_path).num_rows
        reader = {}
        for variant in _VARIANTS:
            dataset = WindowDataset(Path(tmp), "val", variant)
            order = list(range(len(dataset)))
            for i in order:  # maps the file, compiles what the windows need
                dataset[i]
            shuffled = order.copy()
            random.Random(0).shuffle(shuffled)
            for name, indices in (("sequential", order), ("shuffled", shuffled)):
                per_window = []
                for _ in range(repeat):
                    fresh = WindowDataset(Path(tmp), "val", variant)  # no record kept yet
                    per_window.append(_cpu_seconds(lambda f=fresh, ix=indices: [f[i] for i in ix])
                                      / len(indices))
                reader[f"{variant.name}_{name}_ms"] = round(1e3 * statistics.median(per_window),
                                                            4)
    return {"scenarios": len(folders), "maps_stored": maps, **sizes,
            "bytes_per_scenario": round(sum(sizes.values()) / len(folders)), "reader": reader}


def _pipeline(folders: list[Path], copies: int, passes: int) -> dict:
    """Thread CPU ms per scenario of ``process_shard`` (what a ``tempens shards`` worker runs
    per task: load, check, encode, fingerprint the sources, write the shard) over ``copies``
    replicas of ``folders``, for each of ``passes`` fresh shards."""
    from pipeline.shards import command
    from pipeline.shards.sources import get_source
    from pipeline.shards.writer import ShardTask, process_shard

    per_scenario = []
    with tempfile.TemporaryDirectory() as tmp:
        source = Path(tmp) / "source" / "val"
        _replicate(folders, source, copies)
        dirs = tuple(str(d) for d in sorted(source.iterdir()))
        out = Path(tmp) / "shards"
        out.mkdir()
        for index in range(passes):  # a new shard each pass: a complete one would be skipped
            task = ShardTask("val", index, dirs, str(out), command.variants_for("val", AV2),
                             get_source("av2", source.parent))
            per_scenario.append(1e3 * _cpu_seconds(lambda task=task: process_shard(task))
                                / copies)
    return {"scenarios": copies, "passes_ms": [round(v, 3) for v in per_scenario],
            "ms_per_scenario": round(statistics.median(per_scenario), 3)}


def _replicate(fixtures: list[Path], split_dir: Path, count: int) -> None:
    """``count`` scenario folders under new ids, their files symlinks to the fixtures'."""
    for i in range(count):
        source = fixtures[i % len(fixtures)]
        new_id = str(uuid.uuid5(uuid.NAMESPACE_URL, f"{source.name}/{i}"))
        folder = split_dir / new_id
        folder.mkdir(parents=True)
        for kind, path in zip(("scenario_{}.parquet", "log_map_archive_{}.json"),
                              scenario_paths(source), strict=True):
            (folder / kind.format(new_id)).symlink_to(path.resolve())


def _memory_mb(pid: int) -> dict[str, float | None]:
    """Current and peak RSS of process ``pid`` in MB (MiB).

    The peak is the kernel's high-water mark of the process's current address space
    (``VmHWM``, Linux only): ``getrusage``'s ``ru_maxrss`` would also count the parent's
    memory that a spawned Dask worker carried over fork and exec.
    """
    peak = high_water_mib(pid)
    return {"rss_mb": round(rss_mib(pid), 1),
            "peak_rss_mb": None if peak is None else round(peak, 1)}


def _memory_scaling(folders: list[Path], sizes: list[int], batch_size: int) -> list[dict]:
    """Peak RSS of the one worker process of a LocalCluster running ``tempens shards`` on
    ``n`` scenarios, for each ``n`` of ``sizes`` (a fresh cluster each: peaks do not carry)."""
    from distributed import Client, LocalCluster

    from pipeline.shards import command

    out = []
    for n in sizes:
        with tempfile.TemporaryDirectory() as tmp, LocalCluster(
                n_workers=1, threads_per_worker=1, processes=True,
                dashboard_address=None) as cluster, Client(cluster) as client:
            root = Path(tmp) / "av2"
            _replicate(folders, root / "val", n)
            [pid] = client.run(os.getpid).values()  # a builtin: imports nothing there
            before = _memory_mb(pid)
            spec = command.ShardSpec(root, Path(tmp) / "shards", ("val",), batch_size,
                                     cluster=ClusterSpec(cluster.scheduler_address))
            with contextlib.redirect_stdout(io.StringIO()), \
                    contextlib.redirect_stderr(io.StringIO()):
                wall = timed(lambda spec=spec: command.build_shards(spec))[1]
            after = _memory_mb(pid)
            shards = sorted((root.parent / "shards" / "val").glob("shard-*.parquet"))
            out.append({"scenarios": n, "shards": len(shards), "wall_s": round(wall, 1),
                        "worker_rss_before_mb": before["rss_mb"],
                        "worker_peak_rss_mb": after["peak_rss_mb"],
                        "worker_rss_after_mb": after["rss_mb"],
                        "client_rss_mb": _memory_mb(os.getpid())["rss_mb"]})
    return out


def run(args: argparse.Namespace) -> int:
    folders = sorted(p for p in args.fixtures.iterdir() if p.is_dir())
    if not folders:
        print(f"bench-shards: no scenario folders in {args.fixtures}")
        return 1
    core = _pin_one_core()
    torch.set_num_threads(1)  # one core: torch's thread pool would only spin
    fresh_s = _fresh_process(folders[0])
    warm = _cpu_seconds(lambda: [_windows(load_scenario(f)) for f in folders])  # imports
    wall = time.perf_counter()
    stages = ("load", "check", "encode", "windows", "decode", "decoded_windows",
              "write", "write_unchecked", "read", "read_unchecked")
    times: dict[str, dict[str, list[float]]] = {f.name: {s: [] for s in stages} for f in folders}
    sizes: dict[str, int] = {}
    scratch = tempfile.TemporaryDirectory()
    work = Path(scratch.name)
    for _ in range(args.repeat):
        for folder in folders:
            t = times[folder.name]
            record, elapsed = timed(lambda folder=folder: load_scenario(folder), THREAD_CPU)
            t["load"].append(elapsed)
            t["check"].append(_cpu_seconds(lambda record=record: [
                check_variant(record, v) for v in _VARIANTS]))
            rows, elapsed = timed(lambda record=record: _rows(record), THREAD_CPU)
            t["encode"].append(elapsed)
            # Page CRCs on and off side by side, each the table write or decode alone.
            t["write_unchecked"].append(_cpu_seconds(lambda rows=rows: _write(work, rows,
                                                                              False)))
            t["read_unchecked"].append(_cpu_seconds(lambda: _read(work, False)))
            t["write"].append(_cpu_seconds(lambda rows=rows: _write(work, rows)))
            t["read"].append(_cpu_seconds(lambda: _read(work)))
            size = _write(work, rows)
            t["windows"].append(_cpu_seconds(lambda record=record: _windows(record)))
            decoded, elapsed = timed(lambda: _read(work), THREAD_CPU)
            t["decode"].append(elapsed)
            t["decoded_windows"].append(_cpu_seconds(lambda decoded=decoded: _windows(decoded)))
            sizes[folder.name] = size
    scratch.cleanup()
    av2_times: dict[str, list[float]] = {f.name: [] for f in folders}
    for _ in range(args.av2_repeat):
        for folder in folders:
            parquet, map_json = scenario_paths(folder)
            av2_times[folder.name].append(_cpu_seconds(lambda parquet=parquet, map_json=map_json: (
                load_argoverse_scenario_parquet(parquet),
                ArgoverseStaticMap.from_json(map_json))))

    wall = time.perf_counter() - wall
    disk = _disk_and_reader(folders, args.reader_repeat)
    pipeline = _pipeline(folders, args.pipeline_copies, args.pipeline_passes)
    memory = _memory_scaling(folders, args.memory_sizes, args.batch_size)
    peaks = [m["worker_peak_rss_mb"] for m in memory if m["worker_peak_rss_mb"] is not None]
    growth = round(peaks[-1] - peaks[0], 1) if peaks else None
    per_fixture = {}
    for folder in folders:
        median = {s: 1e3 * statistics.median(v) for s, v in times[folder.name].items()}
        best = {s: 1e3 * min(v) for s, v in times[folder.name].items()}
        raw = sum(p.stat().st_size for p in scenario_paths(folder))
        per_fixture[folder.name] = {
            **{f"{s}_ms": round(v, 3) for s, v in median.items()},
            "ours_ms": round(sum(median[s] for s in _SHARDS_STAGES), 3),
            "ours_min_ms": round(sum(best[s] for s in _SHARDS_STAGES), 3),
            "ours_with_windows_ms": round(
                sum(median[s] for s in (*_SHARDS_STAGES, "windows")), 3),
            "reader_ms": round(median["decode"] + median["decoded_windows"], 3),
            "av2_loaders_ms": round(1e3 * statistics.median(av2_times[folder.name]), 3),
            "encoded_bytes": sizes[folder.name],
            "raw_bytes": raw,
        }
    mean = {key: round(statistics.fmean(f[key] for f in per_fixture.values()), 3)
            for key in next(iter(per_fixture.values()))}
    hours = AV2_SCENARIOS * mean["ours_ms"] / 1e3 / args.cores / 3600
    host = Host.capture()
    result = {
        "machine": {"platform": host.platform, "python": host.python,
                    "cpu_count": host.cpu_count, "pinned_core": core,
                    "load_average": load_average()},
        "method": {"repeat": args.repeat, "av2_repeat": args.av2_repeat,
                   "clock": "thread CPU time", "wall_s": round(wall, 3),
                   "statistic": "median per fixture, mean over fixtures",
                   "ours": "what tempens shards does per scenario: load_scenario + "
                           "check_variant for " + ", ".join(v.name for v in _VARIANTS)
                           + " + the map hash and the scene and map rows (the Parquet write is "
                             "in the shard task)",
                   "windows": "cut_window for all frames of both variants (reader-side work; "
                              "ours_with_windows_ms adds it)",
                   "reader": "that shard decoded, the record and its map features + the same "
                             "windows",
                   "encoded_bytes": "the one-scenario shard: scene + map table, no map shared",
                   "fresh_process": "wall s of a new process importing the shard code and "
                                    "converting one scenario",
                   "disk": "one shard of the fixtures: shard file + sidecar + manifest bytes "
                           "per scenario (maps shared within the shard); reader: "
                           "WindowDataset.__getitem__ thread CPU ms per window, median of "
                           f"{args.reader_repeat} passes, each from a fresh dataset",
                   "pipeline": "process_shard (a tempens shards task: also the source "
                               "fingerprints and the shard write) over replicas of the "
                               "fixtures, thread CPU per scenario, median of passes",
                   "memory": "tempens shards on a LocalCluster of 1 worker process per size "
                             f"(batch size {args.batch_size}); the worker's peak RSS is its "
                             "VmHWM",
                   "warmup_s": round(warm, 3)},
        "fresh_process_s": round(fresh_s, 2),
        "per_fixture": per_fixture,
        "average": mean,
        "page_checksum": {
            "write_over_unchecked": round(mean["write_ms"] / mean["write_unchecked_ms"], 3),
            "read_over_unchecked": round(mean["read_ms"] / mean["read_unchecked_ms"], 3),
            "what": "write_table of the scene and map rows, and read_table of them with the "
                    "record rebuilt, with page CRCs (written, verified) against without, "
                    "side by side in each pass"},
        "disk": disk,
        "pipeline": pipeline,
        "memory": {"runs": memory, "peak_growth_mb": growth},
        "targets": {"ms_per_scenario": TARGET_MS, "bytes_per_scenario": TARGET_BYTES,
                    "ms_met": mean["ours_ms"] <= TARGET_MS,
                    "ms_met_best": mean["ours_min_ms"] <= TARGET_MS,
                    "ms_met_pipeline": pipeline["ms_per_scenario"] <= TARGET_MS,
                    "bytes_met": disk["bytes_per_scenario"] <= TARGET_BYTES,
                    "bytes_met_without_shared_maps": mean["encoded_bytes"] <= TARGET_BYTES,
                    "memory_flat": growth is not None and growth <= 0.1 * peaks[0]},
        "projection": {"scenarios": AV2_SCENARIOS, "cores": args.cores,
                       "hours": round(hours, 3),
                       "encoded_gb": round(AV2_SCENARIOS * mean["encoded_bytes"] / 1e9, 2)},
    }
    write_result(args.out, result)

    header = (f"{'scenario':10} {'load':>6} {'check':>6} {'encode':>6} {'ours':>6} "
              f"{'best':>6} {'windows':>7} {'av2':>7} {'reader':>6} {'bytes':>7} {'raw':>8}")
    print(header)
    for name, f in [*per_fixture.items(), ("average", mean)]:
        print(f"{name[:10]:10} {f['load_ms']:6.2f} {f['check_ms']:6.2f} {f['encode_ms']:6.2f} "
              f"{f['ours_ms']:6.2f} {f['ours_min_ms']:6.2f} {f['windows_ms']:7.2f} "
              f"{f['av2_loaders_ms']:7.2f} "
              f"{f['reader_ms']:6.2f} "
              f"{f['encoded_bytes']:7.0f} {f['raw_bytes']:8.0f}")
    print(f"on disk: {disk['bytes_per_scenario'] / 1e3:.1f} KB/scenario ({disk['scenarios']} "
          f"scenarios, {disk['maps_stored']} maps stored); reader ms/window: "
          + ", ".join(f"{k.removesuffix('_ms')} {v:.3f}" for k, v in disk["reader"].items()))
    for m in memory:
        print(f"memory: {m['scenarios']:6d} scenarios, {m['shards']:3d} shards, "
              f"{m['wall_s']:6.1f} s: worker peak RSS {m['worker_peak_rss_mb']} MB "
              f"(idle {m['worker_rss_before_mb']:.0f}, after {m['worker_rss_after_mb']:.0f}), "
              f"client {m['client_rss_mb']:.0f} MB")
    print(f"fresh process, first scenario: {fresh_s:.1f} s")
    print_summary("bench-shards", args.out,
                  f"{mean['ours_ms']:.2f} ms/scenario on one core, median "
                  f"({mean['ours_min_ms']:.2f} best; target {TARGET_MS}; "
                  f"{mean['ours_with_windows_ms']:.2f} with all 20 windows cut; "
                  f"{pipeline['ms_per_scenario']:.2f} for a whole shard task), "
                  f"{mean['av2_loaders_ms'] / mean['ours_ms']:.0f}x faster than av2's loaders "
                  f"alone; {disk['bytes_per_scenario'] / 1e3:.1f} KB/scenario on disk, "
                  f"{mean['encoded_bytes'] / 1e3:.1f} without shared maps (target "
                  f"{TARGET_BYTES / 1e3:.0f}); worker peak RSS growth {growth} MB; "
                  f"AV2 ({AV2_SCENARIOS} scenarios) on {args.cores} cores: "
                  f"{hours * 60:.1f} min")
    return 0

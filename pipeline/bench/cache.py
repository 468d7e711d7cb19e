"""``tempens bench-cache``: build overhead, bytes per sample, read throughput, codec choice.

On shards of the four AV2 fixtures (built into a temporary folder) or of ``--shards``:

- build: the cache tasks of ``--timing-variant`` run in process (``writer.build_part``, the
  work of a Dask worker), once with the shared build and once with the plain one, each with,
  batch by batch, the plain base forward (collate + ``QCNet.forward``) on the same windows,
  alternately just before and just after the cache's own forward, so both see the same
  machine load; ``shared_over_plain`` = the shared build's time (all of the task but the
  plain forwards: decode, cut, encode, decode, extract, write) / the M plain forwards' time
  (``plain_build_over_plain`` the same for the plain build), with the breakdown (map,
  encoder, decoder, write);
- scenes: the same ratio on the densest fixture and on the dense scene below alone;
- bytes: on-disk bytes per sample and per scene of each variant's store, projected to the
  AV2 train split (``--train-scenarios`` x (scene + targets per scenario x sample));
- read: samples/s of ``CacheDataset`` in training order in this one process, and the ratio
  to ``--agg-rate`` (the aggregation decoder's training consumption, measured elsewhere);
- codecs: each array of the first part re-encoded with candidate codecs (stored bytes,
  decode MB/s) and read in blocks of several chunk lengths;
- memory: the peak RSS of one worker process (a fresh one per scene: imports, the base and
  the cache task's forwards over the scene's M windows, batched as ``cache-queries``
  batches them) on the densest fixture and on ``bench-online``'s dense scene (190 agents,
  169 polygons); ``--memory-windows N`` adds the same with a fixed N windows per forward.

Bases are randomly initialised (``--size``, seed 0): time, bytes and read rates do not depend
on trained weights, except float16 compressibility a little.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import torch
import zarr
from zarr.codecs import BloscCodec, ZstdCodec

from model.qcnet.batch import collate, to_device
from model.qcnet.budget import DEFAULT_BATCH_EDGES, window_edges
from model.qcnet.checkpoint import save_base
from model.qcnet.config import QCNetConfig
from model.qcnet.network import QCNet
from model.variant import AV2, Variant, dataset_variants, get_variant
from pipeline.bench.harness import (
    AV2_SPLIT_SCENARIOS,
    THREAD_CPU,
    add_out,
    fixture_shards,
    in_fresh_process,
    peak_rss_mib,
    print_summary,
    time_calls,
    timed,
    write_result,
)
from pipeline.cache import writer
from pipeline.cache.command import CacheSpec, finish_cache, plan_cache
from pipeline.cache.dataset import CacheDataset
from pipeline.cache.store import (
    COMPRESSOR,
    NBR_FIELDS,
    PL_FIELDS,
    SAMPLE_FIELDS,
    SCENE_FIELDS,
    cache_path,
)
from pipeline.cluster import ClusterSpec
from pipeline.online.scenes import dense_windows
from pipeline.shards.windows import cut_window

#: Scenarios of the AV2 motion-forecasting train split.
AV2_TRAIN_SCENARIOS = AV2_SPLIT_SCENARIOS["train"]
CODECS = {
    "none": None,
    "zstd-1": ZstdCodec(level=1),
    "zstd-3": ZstdCodec(level=3),
    "zstd-9": ZstdCodec(level=9),
    "blosc-zstd-3-shuffle": BloscCodec(cname="zstd", clevel=3, shuffle="shuffle"),
    "blosc-lz4-5-shuffle": BloscCodec(cname="lz4", clevel=5, shuffle="shuffle"),
}
CHUNK_SAMPLES = (4, 16, 64)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shards", type=Path, default=None,
                        help="shard root (default: shards of the AV2 fixtures, built here)")
    parser.add_argument("--split", default="val")
    parser.add_argument("--variants", nargs="+",
                        default=[v.name for v in dataset_variants(AV2)])
    parser.add_argument("--timing-variant", default="50_60")
    parser.add_argument("--size", choices=("full", "small"), default="full")
    parser.add_argument("--agents", default="scored",
                        help="targets (scored: as on train, whose size is projected)")
    parser.add_argument("--limit", type=int, default=None, help="first N scenarios")
    parser.add_argument("--scenarios-per-part", type=int, default=128)
    parser.add_argument("--batch-edges", type=int, default=DEFAULT_BATCH_EDGES)
    parser.add_argument("--windows-per-batch", type=int, default=None)
    parser.add_argument("--dense-agents", type=int, default=190)
    parser.add_argument("--dense-polygons", type=int, default=169)
    parser.add_argument("--memory-windows", type=int, default=None,
                        help="also measure the memory with this fixed number of windows per "
                             "forward (the old batching was 16)")
    parser.add_argument("--memory-only", action="store_true",
                        help="only the memory section (of --timing-variant)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (as a worker)")
    parser.add_argument("--batch-size", type=int, default=64, help="read batch size")
    parser.add_argument("--read-seconds", type=float, default=3.0)
    parser.add_argument("--agg-rate", type=float, default=None,
                        help="samples/s the aggregation decoder's training step consumes")
    parser.add_argument("--train-scenarios", type=int, default=AV2_TRAIN_SCENARIOS)
    parser.add_argument("--targets-per-scenario", type=float, default=None,
                        help="targets per train scenario for the projection (default: the "
                             "mean of the benchmarked shards)")
    parser.add_argument("--work", type=Path, default=None,
                        help="folder for shards, bases and caches (default: a temporary one)")
    add_out(parser, "cache")


def cache_spec(args: argparse.Namespace, variant: Variant, shards: Path, ckpt: Path,
               out: Path, build: str = "shared") -> CacheSpec:
    """The benchmarked store: this command's sizes, built on the CPU."""
    return CacheSpec(variant.name, args.split, ckpt, shards, out, agents=args.agents,
                     device="cpu", scenarios_per_part=args.scenarios_per_part,
                     batch_edges=args.batch_edges, windows_per_batch=args.windows_per_batch,
                     build=build, limit=args.limit,
                     cluster=ClusterSpec(threads_per_worker=args.threads))


class PlainForwards:
    """The base as any consumer would run it on a batch of windows (collate +
    ``QCNet.forward``), timed. The cache task calls it before each of its forwards; every
    other batch is run one call later, i.e. after the cache's forward of it, so that neither
    side always comes first (the second run of a batch finds warm allocator caches).
    ``finish`` runs what is still deferred."""

    def __init__(self, model: QCNet):
        self.model, self.seconds, self.windows, self.batches = model, 0.0, 0, 0
        self.cpu_seconds = 0.0  # this thread's CPU time: what other processes do not inflate
        self.deferred: list[dict] | None = None

    def __call__(self, windows: list[dict]) -> None:
        self.finish()
        if self.batches % 2:
            self.deferred = windows
        else:
            self._run(windows)
        self.batches += 1

    def finish(self) -> None:
        if self.deferred is not None:
            self._run(self.deferred)
            self.deferred = None

    @torch.inference_mode()
    def _run(self, windows: list[dict]) -> None:
        cpu = THREAD_CPU()
        self.seconds += timed(lambda: self.model(to_device(collate(windows), "cpu")))[1]
        self.cpu_seconds += THREAD_CPU() - cpu
        self.windows += len(windows)


@torch.inference_mode()
def warm_up(model: QCNet, task: writer.PartTask, variant: Variant) -> None:
    """One untimed forward: the first one of a process pays for allocator and kernel setup."""
    record = writer.shard_store(task.shards, task.split).record(task.scenarios[0])
    model(collate([cut_window(record, variant.num_historical_steps, variant.num_future_steps,
                              variant.latest_step)]))


def build(args: argparse.Namespace, variant: Variant, shards: Path, work: Path,
          with_plain: bool, kind: str = "shared") -> dict:
    """Build one variant's store in process (``kind``: the cache's ``--build``); with
    ``with_plain``, plain forwards alongside, timed apart."""
    torch.manual_seed(0)
    ckpt = save_base(QCNet(QCNetConfig.for_variant(variant, args.size)),
                     work / f"base-{variant.name}.ckpt")
    root = work / f"cache-{kind}"
    shutil.rmtree(cache_path(root, variant, args.split), ignore_errors=True)
    plan = plan_cache(cache_spec(args, variant, shards, ckpt, root, kind))
    model, _ = writer.load_model(str(ckpt), plan.attrs["base_sha256"], "cpu")  # loaded once
    warm_up(model, plan.tasks[0], variant)
    plain = PlainForwards(model)

    def build_parts() -> list[dict]:
        summaries = [writer.build_part(task, plain if with_plain else None)
                     for task in plan.tasks]
        plain.finish()
        return summaries

    cpu = THREAD_CPU()
    summaries, seconds = timed(build_parts)
    cache_s = seconds - plain.seconds
    cache_cpu_s = THREAD_CPU() - cpu - plain.cpu_seconds
    attrs = finish_cache(plan, summaries)
    out = {"path": str(plan.path), "num_samples": attrs["num_samples"],
           "num_scenes": attrs["num_scenes"], "cache_s": cache_s, "cache_cpu_s": cache_cpu_s,
           "stages_s": {k: sum(s["timing"][k] for s in summaries) for k in summaries[0]["timing"]}}
    if with_plain:
        # The cache's decoder only works for its targets (``writer.decode_targets``), so its
        # forwards are cheaper than the plain ones; the rest is the caching machinery.
        machinery = cache_s - out["stages_s"]["forward_s"]
        out.update(windows=plain.windows, plain_s=plain.seconds, plain_cpu_s=plain.cpu_seconds,
                   build_over_plain=cache_s / plain.seconds, machinery_s=machinery,
                   machinery_over_plain=machinery / plain.seconds)
    return out


def scene_ratio(model: QCNet, variant: Variant, windows: list[dict], agents: str,
                batch_edges: int | None, repeats: int = 2) -> dict:
    """The shared build's work on one scene (``PartBuilder``: prepare, encode, decode,
    extract; no write) over the M plain forwards of its windows, interleaved as in
    ``build``, ``repeats`` times; with the build's breakdown."""
    plain = PlainForwards(model)
    builder = writer.PartBuilder(model, variant, agents, True, "cpu", None, plain,
                                 batch_edges, build="shared")

    def build_scene() -> None:
        for i in range(repeats):
            builder.add_windows(f"scene{i}", lambda: windows)
        builder.finish()
        plain.finish()

    shared_s = timed(build_scene)[1] - plain.seconds
    return {"agents": int(windows[-1]["agent__num_nodes"]),
            "polygons": int(len(windows[-1]["map_polygon__position"])),
            "windows": plain.windows, "shared_s": shared_s, "plain_s": plain.seconds,
            "shared_over_plain": shared_s / plain.seconds,
            "breakdown_s": builder.timing.as_dict()}


def scene_ratios(args: argparse.Namespace, variant: Variant, scenes: dict[str, list[dict]]
                 ) -> dict:
    """``scene_ratio`` on each of ``bench_scenes``."""
    torch.manual_seed(0)
    model = QCNet(QCNetConfig.for_variant(variant, args.size)).eval()
    with torch.inference_mode():  # untimed: the first forward sets the allocator up
        model(collate([next(iter(scenes.values()))[-1]]))
    out = {}
    for name, windows in scenes.items():
        out[name] = scene_ratio(model, variant, windows, args.agents, args.batch_edges)
        b = out[name]["breakdown_s"]
        print(f"bench-cache scene {name} ({out[name]['agents']} agents): shared build "
              f"{out[name]['shared_s']:.2f} s over M plain forwards {out[name]['plain_s']:.2f} s"
              f" = {out[name]['shared_over_plain']:.3f} (map {b['map_s']:.2f}, encoder "
              f"{b['encoder_s']:.2f} of which restart {b['restart_s']:.2f}, decoder "
              f"{b['decoder_s']:.2f} s)", flush=True)
    return out


def store_bytes(path: Path, num_samples: int, num_scenes: int, train_scenarios: int,
                targets: float | None = None) -> dict:
    """On-disk bytes by field group, per sample / scene, and projected to the train split."""
    groups = {"sample": SAMPLE_FIELDS, "scene": (*SCENE_FIELDS, *NBR_FIELDS, *PL_FIELDS)}
    sizes = {g: 0 for g in groups} | {"metadata": 0}
    by_field: dict[str, int] = {}
    for file in path.rglob("*"):
        if not file.is_file():
            continue
        rel = file.relative_to(path).parts
        field = rel[2] if len(rel) > 3 and rel[0] == "parts" else None
        if field is None or file.name == "zarr.json":
            sizes["metadata"] += file.stat().st_size
            continue
        by_field[field] = by_field.get(field, 0) + file.stat().st_size
        group = next(g for g, fields in groups.items() if field in fields)
        sizes[group] += file.stat().st_size
    per_sample = sizes["sample"] / num_samples
    per_scene = (sizes["scene"] + sizes["metadata"]) / num_scenes
    measured = num_samples / num_scenes
    targets = measured if targets is None else targets
    return {
        "bytes": sizes, "by_field": dict(sorted(by_field.items())),
        "per_sample": per_sample, "per_scene": per_scene, "targets_per_scenario": measured,
        "per_sample_all_in": per_sample + per_scene / measured,
        "projected_targets_per_scenario": targets,
        "projected_train_bytes": train_scenarios * (per_scene + targets * per_sample),
        "projected_train_scenarios": train_scenarios,
    }


def read_rate(path: Path, batch_size: int, seconds: float) -> dict:
    """Samples/s of the training-order dataset in this process (whole epochs)."""
    ds = CacheDataset(path, batch_size=batch_size, seed=0)
    samples = epochs = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds or epochs == 0:
        ds.set_epoch(epochs)
        samples += sum(len(b.track_id) for b in ds)
        epochs += 1
    elapsed = time.perf_counter() - start
    return {"samples_per_s": samples / elapsed, "epochs": epochs, "samples": samples,
            "batch_size": batch_size}


def codec_table(part: Path, work: Path, repeats: int = 3) -> dict:
    """Each array of one part under each codec: stored/raw ratio and decode MB/s; plus
    block-read time per sample of the big arrays for several chunk lengths, one shard per
    array (the store's layout) or one file per chunk (``COMPRESSOR``)."""
    src = zarr.open_group(str(part), mode="r")
    arrays = {k: src[k][...] for k in src.array_keys()}
    raw = sum(a.nbytes for a in arrays.values())
    table = {}
    for name, codec in CODECS.items():
        group = zarr.open_group(str(work / f"codec-{name}"), mode="w")
        stored, decode_s = 0, 0.0
        for key, data in arrays.items():
            array = group.create_array(key, data=data, compressors=codec, fill_value=0,
                                       chunks=data.shape if data.size else "auto")
            stored += array.nbytes_stored()
            decode_s += time_calls(lambda a=array: a[...], repeats).min
        table[name] = {"ratio": stored / raw, "decode_MBps": raw / decode_s / 1e6}
    chunking = {}
    big = {k: arrays[k] for k in ("mode_queries", "traj", "x_hist")}
    n = len(big["traj"])
    for rows in CHUNK_SAMPLES:
        for sharded in (True, False):
            group = zarr.open_group(str(work / f"chunks-{rows}-{sharded}"), mode="w")
            stored = [group.create_array(
                k, data=v, chunks=(rows, *v.shape[1:]), compressors=COMPRESSOR, fill_value=0,
                shards=(-(-n // rows) * rows, *v.shape[1:]) if sharded else None)
                for k, v in big.items()]

            def read_blocks(arrays=stored, rows=rows):
                for start in range(0, n, rows):
                    for a in arrays:
                        a[start:start + rows]

            chunking[f"{rows}{'' if sharded else '-unsharded'}"] = {
                "chunk_bytes": int(big["traj"][:rows].nbytes),
                "us_per_sample": time_calls(read_blocks, repeats).min / n * 1e6}
    return {"raw_bytes": raw, "codecs": table, "chunk_samples": chunking}


def worker_peak(variant_name: str, size: str, threads: int, windows: list[dict],
                batch_edges: int | None, windows_per_batch: int | None) -> dict:
    """The cache task's forwards over one scene -> this process's peak RSS (run it in a
    fresh process: ``harness.in_fresh_process``)."""
    torch.set_num_threads(threads)
    variant = get_variant(variant_name)
    torch.manual_seed(0)
    model = QCNet(QCNetConfig.for_variant(variant, size)).eval()
    batches: list[int] = []
    builder = writer.PartBuilder(model, variant, "scored", True, "cpu", windows_per_batch,
                                 lambda ws: batches.append(len(ws)), batch_edges)

    def build_scene() -> None:
        builder.add_windows("scene", lambda: windows)
        builder.finish()

    seconds = timed(build_scene)[1]
    return {"peak_rss_gib": peak_rss_mib() / 1024, "batches": batches, "seconds": seconds}


def densest_fixture(shards: Path, split: str, variant: Variant) -> tuple[str, list[dict]]:
    """The scenario whose latest window has the most agents, and its M windows."""
    store = writer.shard_store(str(shards), split)
    best: tuple[int, str, list[dict]] | None = None
    for i, sid in enumerate(store.scenario_ids):
        record = store.record(i)
        windows = [cut_window(record, variant.num_historical_steps, variant.num_future_steps,
                              c) for c in variant.frame_steps]
        agents = int(windows[-1]["agent__num_nodes"])
        if best is None or agents > best[0]:
            best = (agents, sid, windows)
    assert best is not None, f"no scenarios under {shards}/{split}"
    return best[1], best[2]


def bench_scenes(args: argparse.Namespace, shards: Path, variant: Variant
                 ) -> dict[str, list[dict]]:
    """The two scenes the memory and per-scene timings use, by name: the densest scenario of
    the shards and the dense synthetic scene, each as its M windows."""
    sid, fixture = densest_fixture(shards, args.split, variant)
    return {f"fixture_{sid[:8]}": fixture,
            f"dense_{args.dense_agents}x{args.dense_polygons}": dense_windows(
                variant, args.dense_agents, args.dense_polygons)}


def memory(args: argparse.Namespace, variant: Variant, scenes: dict[str, list[dict]]) -> dict:
    """Peak RSS of one worker per scene and batching (see the module docstring)."""
    batchings = {f"budget_{args.batch_edges}_edges": (args.batch_edges, args.windows_per_batch)}
    if args.memory_windows:
        batchings[f"fixed_{args.memory_windows}_windows"] = (None, args.memory_windows)
    config = QCNetConfig.for_variant(variant, args.size)
    out: dict = {}
    for name, windows in scenes.items():
        edges = [window_edges(w, config) for w in windows]
        out[name] = {"agents": int(windows[-1]["agent__num_nodes"]),
                     "polygons": int(len(windows[-1]["map_polygon__position"])),
                     "edges_per_window_max": max(edges)}
        for label, (budget, cap) in batchings.items():
            out[name][label] = in_fresh_process(worker_peak, variant.name, args.size,
                                                args.threads, windows, budget, cap)
            print(f"bench-cache memory {name} ({out[name]['agents']} agents, "
                  f"{out[name]['polygons']} polygons), {label}: peak RSS "
                  f"{out[name][label]['peak_rss_gib']:.2f} GiB, batches "
                  f"{out[name][label]['batches']}", flush=True)
    return out


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="bench-cache-") as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        shards = args.shards or fixture_shards(work / "shards")
        report: dict = {"shards": str(shards), "split": args.split, "size": args.size,
                        "agents": args.agents, "threads": args.threads, "variants": {}}
        timing_variant = get_variant(args.timing_variant)
        scenes = bench_scenes(args, shards, timing_variant)
        report["memory"] = memory(args, timing_variant, scenes)
        if not args.memory_only:
            report["scenes"] = scene_ratios(args, timing_variant, scenes)
        for name in [] if args.memory_only else args.variants:
            variant = get_variant(name)
            timing = name == args.timing_variant
            built = build(args, variant, shards, work, timing)
            path = Path(built.pop("path"))
            entry = {"build": built, "bytes": store_bytes(path, built["num_samples"],
                                                          built["num_scenes"],
                                                          args.train_scenarios,
                                                          args.targets_per_scenario)}
            if timing:
                # The reference build on the same scenarios, timed the same way, beside it.
                entry["build_plain"] = build(args, variant, shards, work, True, "plain")
                del entry["build_plain"]["path"]
                entry["shared_over_plain"] = built["build_over_plain"]
                entry["plain_build_over_plain"] = entry["build_plain"]["build_over_plain"]
                entry["read"] = read_rate(path, args.batch_size, args.read_seconds)
                if args.agg_rate:
                    entry["read"]["ratio_to_agg"] = (entry["read"]["samples_per_s"]
                                                     / args.agg_rate)
                entry["codecs"] = codec_table(path / "parts" / "00000", work)
            report["variants"][name] = entry
            b, s = entry["build"], entry["bytes"]
            line = (f"bench-cache {name}: {b['num_samples']} samples, {s['per_sample'] / 1e3:.1f}"
                    f" kB/sample + {s['per_scene'] / 1e3:.1f} kB/scene, projected train "
                    f"{s['projected_train_bytes'] / 1e9:.0f} GB")
            if "shared_over_plain" in entry:
                line += (f"; shared build {b['cache_s']:.1f} s over M plain forwards "
                         f"{b['plain_s']:.1f} s = shared_over_plain "
                         f"{entry['shared_over_plain']:.3f} (plain build "
                         f"{entry['plain_build_over_plain']:.3f})")
            if "read" in entry:
                line += f"; read {entry['read']['samples_per_s']:.0f} samples/s"
            print(line)
    write_result(args.out, report)
    print_summary("bench-cache", args.out)
    return 0

"""``tempens bench-soak``: shards and the query cache at scale on a real Dask cluster,
killed halfway and started again.

The soak runs the pipeline as a user runs it on a machine of their own: ``dask scheduler``
and ``--workers`` ``dask worker`` processes, each stage a ``tempens`` client given
``--scheduler``. The scheduler preloads ``pipeline.bench.timeline``, so every part's compute
interval and worker are on record, and this process samples every worker's RSS.

1. A synthetic world of ``--scenarios`` scenarios in one split (a seed no study uses).
2. ``tempens shards`` over it.
3. ``tempens cache-queries`` (every scored agent). Once ``--kill-at`` of its parts are
   complete, the client, the scheduler and the workers are SIGKILLed together; a new cluster
   runs the same command again, which finishes the store.
4. The uninterrupted reference (``--reference``): ``full``, the same command into another
   store on a fresh cluster, every part compared; ``sample`` (the default, a fraction of the
   time), the parts in flight at the kill and ``SAMPLE`` others from each side of it, built
   again here in one process by the same ``build_part`` into a store of the same plan.

The JSON records each part's seconds and its worker's peak RSS, whether the run stayed flat
(the last tenth of parts within ``FLAT`` of the first tenth, in seconds per scenario and in
RSS), which complete parts the rerun built again (none should be), and every part's digest
against the reference's. ``--svg`` draws seconds and RSS per part over the run.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import psutil
import zarr

from model.errors import InputError, StageError
from model.variant import get_variant
from pipeline.bench.harness import MIB, Host, add_out, print_summary, write_result
from pipeline.bench.timeline import TIMELINE_ENV, read_timeline
from pipeline.cache.command import CacheSpec, plan_cache
from pipeline.cache.store import cache_path
from pipeline.cache.writer import build_part
from pipeline.options import add_base_ckpt, add_variant

#: The soak's world seed: no study's world uses it, so its scenarios are new to every base.
SOAK_SEED = 4177
#: "Flat": the last tenth of parts within this share of the first tenth.
FLAT = 0.10
_PART = re.compile(r"-part-(\d+)-")
#: The reference builds: every part on a fresh cluster, a sample in process, or none.
REFERENCES = ("full", "sample", "none")
#: Parts the sample reference takes from each side of the kill, besides those in flight.
SAMPLE = 3


@dataclass(frozen=True)
class SoakSpec:
    """One soak: where it works, what it caches, and when it kills the run."""

    work: Path
    base_ckpt: Path
    variant: str = "50_60"
    scenarios: int = 20_000
    split: str = "val"
    workers: int = 2
    kill_at: float = 0.5  # share of the cache's parts complete when the run is killed
    scenarios_per_part: int = 128
    reference: str = "sample"  # one of REFERENCES: what is built again uninterrupted
    out: Path = Path("soak.json")
    svg: Path | None = None

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> SoakSpec:
        return cls(args.work, args.base_ckpt, args.variant, args.scenarios, args.split,
                   args.workers, args.kill_at, args.scenarios_per_part, args.reference,
                   args.out, args.svg)


def tempens(*argv: str) -> list[str]:
    """The command line of a ``tempens`` client in this interpreter."""
    return [sys.executable, "-m", "pipeline.cli", *argv]


def spawn(argv: list[str], log: Path, env: dict[str, str]) -> subprocess.Popen:
    """``argv`` in its own session, its output appended to ``log`` (the child holds the
    file; this process closes its own handle at once)."""
    with log.open("a") as sink:
        return subprocess.Popen(argv, env=env, start_new_session=True, stdout=sink,
                                stderr=subprocess.STDOUT)


class Cluster:
    """``dask scheduler`` and ``workers`` ``dask worker`` processes, each in its own session
    (so that one signal reaches a process and its children), and their RSS sampled."""

    def __init__(self, folder: Path, workers: int) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        self.folder = folder
        self.timeline = folder / "timeline.jsonl"
        address_file = folder / "scheduler.json"
        address_file.unlink(missing_ok=True)
        env = {**os.environ, TIMELINE_ENV: str(self.timeline), "OMP_NUM_THREADS": "1"}
        dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
        self.procs = [spawn([*dask, "--scheduler-file", str(address_file), "--port", "0",
                             "--no-dashboard", "--preload", "pipeline.bench.timeline"],
                            folder / "scheduler.log", env)]
        deadline = time.monotonic() + 60
        while not address_file.is_file():
            if time.monotonic() > deadline or self.procs[0].poll() is not None:
                self.kill()
                raise StageError(f"the Dask scheduler did not start; see {folder}/scheduler.log")
            time.sleep(0.2)
        self.address = json.loads(address_file.read_text())["address"]
        for i in range(workers):
            self.procs.append(spawn(
                [sys.executable, "-m", "distributed.cli.dask_worker", self.address,
                 "--nthreads", "1", "--nworkers", "1", "--no-dashboard",
                 "--memory-limit", "0"], folder / f"worker-{i}.log", env))
        self.samples: list[tuple[float, int, float]] = []  # (epoch s, pid, RSS MiB)
        self._stop = threading.Event()
        self._sampler = threading.Thread(target=self._sample, daemon=True)
        self._sampler.start()

    def _sample(self) -> None:
        while not self._stop.wait(0.5):
            now = time.time()
            for launcher in self.procs[1:]:
                try:
                    for proc in [psutil.Process(launcher.pid),
                                 *psutil.Process(launcher.pid).children(recursive=True)]:
                        self.samples.append((now, proc.pid, proc.memory_info().rss / MIB))
                except psutil.Error:
                    continue

    def kill(self) -> None:
        """SIGKILL every process of the cluster (and their children) at once."""
        self._stop.set()
        for proc in self.procs:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        for proc in self.procs:
            proc.wait()


@contextmanager
def cluster(folder: Path, workers: int) -> Iterator[Cluster]:
    running = Cluster(folder, workers)
    try:
        yield running
    finally:
        running.kill()


def complete_parts(store: Path) -> dict[str, int]:
    """Each complete part's name -> its ``zarr.json``'s inode (a rebuild renames a new one
    into place, so a part built twice has a new inode)."""
    parts = store / "parts"
    if not parts.is_dir():
        return {}
    return {p.name: (p / "zarr.json").stat().st_ino for p in sorted(parts.iterdir())
            if (p / "zarr.json").is_file()}


def part_digest(part: Path) -> str:
    """sha256 over a part's arrays (name, dtype, shape, bytes) and its attrs."""
    group = zarr.open_group(str(part), mode="r")
    digest = hashlib.sha256(json.dumps(group.attrs.asdict(), sort_keys=True).encode())
    for name, array in sorted(group.arrays()):
        data = np.ascontiguousarray(array[...])
        digest.update(f"{name}:{data.dtype}:{data.shape}".encode())
        digest.update(data.tobytes())
    return digest.hexdigest()


def store_digests(store: Path) -> dict[str, str]:
    """Each complete part's ``part_digest``."""
    return {name: part_digest(store / "parts" / name) for name in complete_parts(store)}


def combined(digests: dict[str, str]) -> str:
    """One sha256 over a store's part digests."""
    return hashlib.sha256(json.dumps(digests, sort_keys=True).encode()).hexdigest()


def run_client(argv: list[str], log: Path, kill_when=None, cluster_: Cluster | None = None
               ) -> dict:
    """Run one ``tempens`` client to its end, or SIGKILL it with the cluster as soon as
    ``kill_when()`` is true; -> ``{"rc", "wall_s", "killed"}``."""
    start = time.perf_counter()
    with log.open("a") as sink:
        client = subprocess.Popen(argv, stdout=sink, stderr=subprocess.STDOUT,
                                  start_new_session=True)
        killed = False
        while client.poll() is None:
            if kill_when is not None and kill_when():
                os.killpg(client.pid, signal.SIGKILL)
                if cluster_ is not None:
                    cluster_.kill()
                killed = True
                break
            time.sleep(0.2)
        rc = client.wait()
    if rc != 0 and not killed:
        raise StageError(f"{' '.join(argv[2:4])} exited with {rc}; see {log}")
    return {"rc": rc, "wall_s": time.perf_counter() - start, "killed": killed}


def part_rows(timeline: Sequence[dict], samples: Sequence[tuple[float, int, float]],
              sizes: dict[int, int], t0: float) -> list[dict]:
    """One row per cache part that finished: its index, start (s after ``t0``), seconds,
    seconds per scenario, its worker and that worker's peak RSS while it ran."""
    rows = []
    for line in timeline:
        match = _PART.search(line["key"])
        if match is None or line["state"] != "memory":
            continue
        index = int(match.group(1))
        during = [rss for t, pid, rss in samples
                  if pid == line["pid"] and line["start"] - 0.5 <= t <= line["stop"] + 0.5]
        seconds = line["stop"] - line["start"]
        rows.append({"part": index, "start_s": line["start"] - t0, "seconds": seconds,
                     "s_per_scenario": seconds / max(1, sizes.get(index, 1)),
                     "worker_pid": line["pid"],
                     "peak_rss_mib": max(during) if during else None})
    return sorted(rows, key=lambda r: r["start_s"])


def flatness(rows: Sequence[dict]) -> dict:
    """The first and last tenth of ``rows`` (in order of start): median seconds per scenario
    and median peak RSS, their ratios, and whether both stay within ``FLAT``."""
    tenth = max(1, len(rows) // 10)
    first, last = rows[:tenth], rows[-tenth:]

    def median(rows_, key):
        values = [r[key] for r in rows_ if r[key] is not None]
        return statistics.median(values) if values else None

    out = {"parts_per_tenth": tenth}
    for key in ("s_per_scenario", "peak_rss_mib"):
        a, b = median(first, key), median(last, key)
        out[key] = {"first_tenth": a, "last_tenth": b,
                    "ratio": b / a if a and b is not None else None}
    out["flat"] = all(out[k]["ratio"] is not None and abs(out[k]["ratio"] - 1) <= FLAT
                      for k in ("s_per_scenario", "peak_rss_mib"))
    return out


def part_sizes(store: Path) -> dict[int, int]:
    """Each complete part's planned scenarios."""
    return {int(name): len(zarr.open_group(str(store / "parts" / name), mode="r")
                           .attrs["planned"]) for name in complete_parts(store)}


def reached(store: Path, share: float) -> bool:
    """Whether ``share`` of the store's planned parts are complete (False before it has a
    plan)."""
    if not (store / "zarr.json").is_file():
        return False
    planned = zarr.open_group(str(store), mode="r").attrs["num_parts"]
    return len(complete_parts(store)) >= max(1, int(share * planned))


def write_svg(rows: Sequence[dict], path: Path, title: str) -> None:
    """Seconds per scenario and peak RSS of each part against its start, two panels."""
    width, height, pad = 720, 220, 48
    start = [r["start_s"] for r in rows]
    x_max = max(start) or 1.0
    panels = []
    for n, (key, label) in enumerate((("s_per_scenario", "s / scenario"),
                                      ("peak_rss_mib", "peak RSS (MiB)"))):
        values = [r[key] for r in rows if r[key] is not None]
        top = (max(values) if values else 1.0) * 1.1 or 1.0
        y0 = n * (height + pad) + pad
        dots = "".join(
            f'<circle cx="{pad + r["start_s"] / x_max * (width - 2 * pad):.1f}" '
            f'cy="{y0 + height - r[key] / top * height:.1f}" r="2"/>'
            for r in rows if r[key] is not None)
        panels.append(
            f'<g><rect x="{pad}" y="{y0}" width="{width - 2 * pad}" height="{height}" '
            f'fill="none" stroke="#888"/><text x="{pad}" y="{y0 - 6}">{label} '
            f'(0 to {top:.3g}) against start (0 to {x_max:.0f} s)</text>'
            f'<g fill="#1f5fa8">{dots}</g></g>')
    svg = (f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" '
           f'height="{2 * (height + pad) + pad}" font-family="sans-serif" font-size="12">'
           f'<text x="{pad}" y="16">{title}</text>{"".join(panels)}</svg>\n')
    path.write_text(svg)


def make_world(spec: SoakSpec, root: Path) -> None:
    """The soak's world under ``root``, made or finished. synth resumes a world of the same
    parameters (seconds when it is whole), and its record is written before its scenarios,
    so a world stopped halfway is not taken for a whole one."""
    counts = {s: (spec.scenarios if s == spec.split else 0) for s in ("train", "val", "test")}
    print(f"bench-soak: a world of {spec.scenarios} {spec.split} scenarios", flush=True)
    run_client(tempens("synth", "--out", str(root), "--seed", str(SOAK_SEED),
                       *(a for s, n in counts.items() for a in (f"--{s}", str(n)))),
               spec.work / "synth.log")


def run_soak(spec: SoakSpec) -> dict:
    """The whole soak; -> its result (also written to ``spec.out``)."""
    if not 0 < spec.kill_at < 1:
        raise InputError(f"--kill-at must be in (0, 1), got {spec.kill_at}")
    if not spec.base_ckpt.is_file():
        raise InputError(f"{spec.base_ckpt}: no base checkpoint")
    variant = get_variant(spec.variant)
    work = spec.work
    work.mkdir(parents=True, exist_ok=True)
    root, shards = work / "world", work / "shards"
    make_world(spec, root)
    cache_argv = ["cache-queries", "--variant", spec.variant, "--split", spec.split,
                  "--base-ckpt", str(spec.base_ckpt), "--shards", str(shards),
                  "--agents", "scored", "--device", "cpu",
                  "--scenarios-per-part", str(spec.scenarios_per_part)]
    store = cache_path(work / "cache", variant, spec.split)
    result: dict = {"spec": {k: str(v) for k, v in vars(spec).items()},
                    "host": vars(Host.capture())}
    t0 = time.time()

    with cluster(work / "cluster-1", spec.workers) as first:
        print(f"bench-soak: shards on {first.address}", flush=True)
        result["shards"] = run_client(tempens("shards", "--root", str(root), "--out",
                                              str(shards), "--splits", spec.split,
                                              "--scheduler", first.address),
                                      work / "shards.log")
        print("bench-soak: cache-queries, killed when "
              f"{spec.kill_at:.0%} of its parts are complete", flush=True)
        result["cache_interrupted"] = run_client(
            tempens(*cache_argv, "--out", str(work / "cache"), "--scheduler", first.address),
            work / "cache.log", kill_when=lambda: reached(store, spec.kill_at), cluster_=first)
    at_kill = complete_parts(store)
    in_flight = assigned_unfinished(read_timeline(first.timeline))
    with cluster(work / "cluster-2", spec.workers) as second:
        print(f"bench-soak: killed with {len(at_kill)} parts complete; the same command again",
              flush=True)
        result["cache_rerun"] = run_client(
            tempens(*cache_argv, "--out", str(work / "cache"), "--scheduler", second.address),
            work / "cache.log")
    after = complete_parts(store)
    rebuilt = sorted(name for name, inode in at_kill.items() if after.get(name) != inode)
    samples = first.samples + second.samples
    # The rerun's tasks for parts complete at the kill only checked and reused them.
    timeline = read_timeline(first.timeline) + [
        line for line in read_timeline(second.timeline)
        if not ((m := _PART.search(line["key"])) and f"{int(m.group(1)):05d}" in at_kill)]
    rows = part_rows(timeline, samples, part_sizes(store), t0)
    result["kill"] = {
        "parts": len(after), "complete_at_kill": len(at_kill), "in_flight_at_kill": in_flight,
        "complete_parts_built_again": rebuilt,
        "parts_built_by_rerun": len(set(after) - set(at_kill)) + len(rebuilt),
    }
    result["parts"] = rows
    result["flatness"] = flatness(rows)
    peaks: dict[int, float] = {}
    for _, pid, rss in samples:
        peaks[pid] = max(peaks.get(pid, 0.0), rss)
    result["worker_peak_rss_mib"] = {str(pid): rss for pid, rss in sorted(peaks.items())}

    digests = store_digests(store)
    result["digest"] = combined(digests)
    if spec.reference == "full":
        reference = cache_path(work / "cache-reference", variant, spec.split)
        with cluster(work / "cluster-reference", spec.workers) as third:
            print("bench-soak: the uninterrupted reference", flush=True)
            result["cache_reference"] = run_client(
                tempens(*cache_argv, "--out", str(work / "cache-reference"), "--scheduler",
                        third.address), work / "cache-reference.log")
        ref = store_digests(reference)
        result["reference_digest"] = combined(ref)
    elif spec.reference == "sample":
        ref = sample_reference(spec, shards, sorted(at_kill), sorted(set(after) - set(at_kill)),
                               in_flight)
    else:
        ref = None
    if ref is not None:
        result["reference_parts"] = sorted(ref)
        # A full reference holds every part, so a part either store lacks differs too.
        compared = set(ref) | (set(digests) if spec.reference == "full" else set())
        result["parts_differing_from_reference"] = sorted(
            n for n in compared if ref.get(n) != digests.get(n))
    write_result(spec.out, result)
    if spec.svg is not None:
        write_svg(rows, spec.svg, f"bench-soak: {len(rows)} cache parts of {spec.scenarios} "
                                  f"scenarios, killed at {len(at_kill)}")
    return result


def sample_reference(spec: SoakSpec, shards: Path, before: list[str], after: list[str],
                     in_flight: list[str]) -> dict[str, str]:
    """Build the parts in flight at the kill and ``SAMPLE`` parts from each side of it again,
    uninterrupted, in this process into a scratch store of the same plan; -> their digests."""
    rng = np.random.default_rng(0)
    names = set(in_flight)
    for side in (before, after):
        names |= set(rng.choice(side, size=min(SAMPLE, len(side)), replace=False).tolist())
    plan = plan_cache(CacheSpec(spec.variant, spec.split, spec.base_ckpt, shards,
                                spec.work / "cache-sample", agents="scored", device="cpu",
                                scenarios_per_part=spec.scenarios_per_part, overwrite=True))
    print(f"bench-soak: {len(names)} parts built again uninterrupted, here", flush=True)
    digests = {}
    for task in plan.tasks:
        if task.name in names:
            build_part(task)
            digests[task.name] = part_digest(Path(task.path))
    return digests


def assigned_unfinished(timeline: Sequence[dict]) -> list[str]:
    """The cache parts a worker had been given and not finished (the ones in flight)."""
    def parts(state: str) -> set[str]:
        return {f"{int(m.group(1)):05d}" for line in timeline if line["state"] == state
                and (m := _PART.search(line["key"]))}

    return sorted(parts("processing") - parts("memory"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--work", type=Path, required=True,
                        help="folder of the soak's world, shards, caches and logs")
    add_base_ckpt(parser)
    add_variant(parser)
    parser.add_argument("--scenarios", type=int, default=20_000)
    parser.add_argument("--split", default="val", choices=("train", "val", "test"))
    parser.add_argument("--workers", type=int, default=2, help="dask worker processes")
    parser.add_argument("--kill-at", type=float, default=0.5,
                        help="share of the cache's parts complete when everything is killed")
    parser.add_argument("--scenarios-per-part", type=int, default=128)
    parser.add_argument("--reference", choices=REFERENCES, default="sample",
                        help="what is built again uninterrupted to compare digests: every part "
                             "(full), the parts in flight at the kill and a sample (sample)")
    parser.add_argument("--svg", type=Path, default=None,
                        help="also draw seconds and RSS per part over the run")
    add_out(parser, "soak.json")


def run(args: argparse.Namespace) -> int:
    spec = SoakSpec.from_args(args)
    result = run_soak(spec)
    kill, flat = result["kill"], result["flatness"]
    differ = result.get("parts_differing_from_reference")
    print_summary("bench-soak", spec.out, (
        f"{kill['parts']} parts, killed at {kill['complete_at_kill']}, "
        f"{len(kill['complete_parts_built_again'])} complete parts built again, "
        f"flat: {flat['flat']} (s/scenario x{flat['s_per_scenario']['ratio']:.3f}, "
        f"RSS x{flat['peak_rss_mib']['ratio']:.3f})"
        + ("" if differ is None else f", {len(differ)} parts differ from the reference")))
    return 0 if not kill["complete_parts_built_again"] and not differ else 1

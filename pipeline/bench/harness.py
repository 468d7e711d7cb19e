"""What every benchmark shares, so that each bench module holds only what it measures.

- where the shared fixtures lie (``<repo>/../shared``, read in place) and the fixtures' shards;
- clocks and the repeat loop: ``timed`` (one call, the device synchronised around it),
  ``time_calls`` (untimed warm-up calls, then timed ones) and ``Timings`` (their statistics);
- memory: this process's peak RSS, another process's current and peak RSS, the device's
  peak allocation, and ``measure`` (a block's seconds and the device's peak over it);
- ``in_fresh_process``: one call in a new interpreter, whose peak RSS and threads are its own;
- ``Host`` and ``load_average``: the machine facts recorded beside the figures;
- ``add_out``, ``write_result``, ``print_summary``: ``--out`` under ``<data>/bench/``, the
  JSON written atomically, and the closing ``<command>: <summary> -> <path>`` line.

Each bench keeps its own JSON keys (downstream readers depend on them); the harness supplies
values, never key names.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import resource
import statistics
import time
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import psutil
import torch

from model.errors import InputError
from pipeline.files import atomic_write
from pipeline.options import AV2_FIXTURES, SHARED, data_path

T = TypeVar("T")

REPO = Path(__file__).resolve().parents[2]
AV2_VAL = AV2_FIXTURES / "val"
#: The reference QCNet's features_<id>.npz and its random-weight checkpoint.
PARITY = SHARED / "qcnet-parity"
PARITY_CKPT = PARITY / "qcnet_av2_random.ckpt"

MIB = 2**20

#: Scenarios per split of the real AV2 motion-forecasting dataset, what projections scale to.
AV2_SPLIT_SCENARIOS = {"train": 199_908, "val": 24_988, "test": 24_984}

Clock = Callable[[], float]
#: Wall seconds: what a user waits, other processes' use of the cores included.
WALL: Clock = time.perf_counter
#: This thread's CPU seconds: not inflated when other processes share the core.
THREAD_CPU: Clock = time.thread_time

Device = torch.device | str | None


def fixture_shards(out: Path, limit: int | None = None, av2_root: Path = AV2_FIXTURES) -> Path:
    """Shards of ``av2_root``'s val split under ``out`` (one local worker), unless a finished
    build is there already; -> ``out``."""
    # Imported here: Dask is heavy, and only the benches that build shards need it.
    from pipeline.cluster import ClusterSpec
    from pipeline.shards.command import ShardSpec, build_shards

    if not (out / "val" / "manifest.json").is_file():
        build_shards(ShardSpec(av2_root, out, ("val",), limit=limit,
                               cluster=ClusterSpec(workers=1)))
    return out


def _cuda(device: Device) -> torch.device | None:
    """``device`` if it is a CUDA device, else None."""
    if device is None:
        return None
    device = torch.device(device)
    return device if device.type == "cuda" else None


def sync(device: Device) -> None:
    """Wait for ``device``'s queued kernels (CUDA calls return before their kernels finish);
    nothing to wait for on the CPU or for None."""
    cuda = _cuda(device)
    if cuda is not None:
        torch.cuda.synchronize(cuda)


def timed(fn: Callable[[], T], clock: Clock = WALL, device: Device = None) -> tuple[T, float]:
    """``fn()`` and its seconds on ``clock``; the device is synchronised before and after, so
    that exactly the kernels ``fn`` queued count."""
    sync(device)
    start = clock()
    out = fn()
    sync(device)
    return out, clock() - start


@dataclass(frozen=True)
class Timings:
    """Seconds of repeated calls, and the statistics the benches report of them."""

    seconds: tuple[float, ...]

    def __post_init__(self) -> None:
        if not self.seconds:
            raise ValueError("Timings needs at least one time")

    @property
    def median(self) -> float:
        return statistics.median(self.seconds)

    @property
    def min(self) -> float:
        return min(self.seconds)

    def percentile(self, q: float) -> float:
        """numpy's percentile (linear interpolation), ``q`` in [0, 100]."""
        if not 0 <= q <= 100:
            raise ValueError(f"percentile {q} is not in [0, 100]")
        return float(np.percentile(self.seconds, q))


def check_counts(repeats: int, warmup: int = 0,
                 names: tuple[str, str] = ("--repeats", "--warmup")) -> None:
    """Refuse a repeat loop that would time nothing, naming the options (``names``) that set
    it: an InputError, which ``tempens`` prints as one line."""
    if repeats < 1:
        raise InputError(f"{names[0]} must be >= 1, got {repeats}")
    if warmup < 0:
        raise InputError(f"{names[1]} must be >= 0, got {warmup}")


def time_calls(fn: Callable[[], object], repeats: int, warmup: int = 0, clock: Clock = WALL,
               device: Device = None) -> Timings:
    """``warmup`` untimed calls of ``fn`` (the first calls of a process pay for allocator and
    kernel set-up), then ``repeats`` timed ones, each as ``timed`` times it."""
    check_counts(repeats, warmup)
    for _ in range(warmup):
        fn()
    return Timings(tuple(timed(fn, clock, device)[1] for _ in range(repeats)))


def peak_rss_mib() -> float:
    """This process's peak resident set so far, MiB (``ru_maxrss``, KiB on Linux). It may
    include memory carried over the fork and exec that started the process; for another
    process's own peak see ``high_water_mib``."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def rss_mib(pid: int | None = None) -> float:
    """The current resident set of process ``pid`` (default: this one), MiB."""
    return psutil.Process(pid).memory_info().rss / MIB


def high_water_mib(pid: int) -> float | None:
    """The peak resident set of process ``pid``'s current address space (the kernel's
    ``VmHWM``), MiB; None where /proc does not say (not Linux)."""
    status = Path(f"/proc/{pid}/status")
    if not status.exists():
        return None
    for line in status.read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024  # kB
    return None


def cuda_peak_mib(device: Device) -> float | None:
    """The device's peak allocation since its last reset, MiB; None off CUDA."""
    cuda = _cuda(device)
    return None if cuda is None else torch.cuda.max_memory_allocated(cuda) / MIB


@dataclass
class Measurement:
    """What ``measure`` recorded of its block."""

    seconds: float = 0.0
    peak_gpu_mib: float | None = None


@contextmanager
def measure(device: Device) -> Iterator[Measurement]:
    """Wall seconds of the block and the device's peak allocation over it (reset before the
    block; None on the CPU), filled in when the block ends."""
    cuda = _cuda(device)
    if cuda is not None:
        torch.cuda.synchronize(cuda)
        torch.cuda.reset_peak_memory_stats(cuda)
    out = Measurement()
    start = time.perf_counter()
    yield out
    sync(device)
    out.seconds = time.perf_counter() - start
    out.peak_gpu_mib = cuda_peak_mib(device)


def in_fresh_process(fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)`` in a new interpreter, spawned rather than forked, so that its peak RSS,
    thread pool and imports are its own; its exception is raised here. ``fn`` must be a
    module-level function (the child imports it) and ``args`` picklable."""
    if "<" in getattr(fn, "__qualname__", "<"):  # <lambda>, <locals>: not importable
        raise TypeError(f"in_fresh_process needs a module-level function, got {fn!r}")
    with ProcessPoolExecutor(max_workers=1,
                             mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


@dataclass(frozen=True)
class Host:
    """The machine facts a bench records beside its figures (each under its own keys)."""

    platform: str
    python: str
    processor: str  # often empty on Linux
    machine: str  # the architecture, e.g. x86_64
    torch: str
    cpu_count: int | None

    @classmethod
    def capture(cls) -> Host:
        return cls(platform.platform(), platform.python_version(), platform.processor(),
                   platform.machine(), torch.__version__, os.cpu_count())

    @property
    def cpu(self) -> str:
        """The processor's name, else the architecture."""
        return self.processor or self.machine


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (the machine is shared: how busy it was); None
    where the platform has none."""
    return list(os.getloadavg()) if hasattr(os, "getloadavg") else None


def add_out(parser: argparse.ArgumentParser, name: str) -> None:
    """``--out``, by default ``<data>/bench/<name>.json``."""
    parser.add_argument("--out", type=Path, default=data_path("bench", f"{name}.json"),
                        help=f"the JSON result (default <data>/bench/{name}.json)")


def write_result(path: Path, result: Mapping[str, Any]) -> str:
    """``result`` as JSON at ``path`` (parents created); -> the text.

    The text goes to a temporary file beside ``path``, renamed over it: a reader, or a run
    killed mid-write, never sees half a file, and a result that does not serialise leaves
    the previous one in place. Benches write before they print their summary, so that a
    summary that fails to format loses no measurement.
    """
    if not isinstance(result, Mapping):
        raise TypeError(f"a bench result is a mapping, got {type(result).__name__}")
    text = json.dumps(result, indent=1)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda tmp: tmp.write_text(text))
    return text


def print_summary(command: str, out: Path, text: str = "") -> None:
    """A bench's closing line, ``<command>: <text> -> <out>`` (``<command> -> <out>`` without
    ``text``): the figure to look at first, and where the rest is."""
    print(f"{command}: {text} -> {out}" if text else f"{command} -> {out}", flush=True)

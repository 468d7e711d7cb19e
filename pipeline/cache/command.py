"""``tempens cache-queries``: run the frozen base once per window into a Zarr query cache.

The plan (which scenarios go into which part) is a function of the shards, ``--limit`` and
``--scenarios-per-part`` only. Root attrs record provenance and plan first, with
``complete: false``; each Dask task writes one part; the driver writes the summary and
``complete: true`` last. A rerun with the same provenance and plan reuses every complete part
that still decodes and builds the rest, so a killed run resumes and ends with the same bytes
as an uninterrupted one.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import zarr
from distributed import Client, KilledWorker, as_completed
from distributed.comm import CommClosedError
from tqdm import tqdm

from model.base import QCNET
from model.bases import load_frozen
from model.checkpoint import sha256_file
from model.errors import InputError, StageError
from model.qcnet.budget import DEFAULT_BATCH_EDGES
from model.variant import BENCHMARK_OBSERVED, Variant, get_variant
from pipeline.cache.store import (
    EMBEDDING_DTYPES,
    KIND,
    SAMPLE_FIELDS,
    CacheMismatchError,
    cache_path,
    field_dtype,
    first_difference,
    part_name,
    provenance,
    sample_block,
)
from pipeline.cache.writer import (
    BUILDS,
    TARGET_CATEGORIES,
    PartTask,
    build_part,
    field_shapes,
)
from pipeline.cluster import ClusterSpec, add_cluster_arguments, dask_client
from pipeline.errors import check_losses
from pipeline.options import add_base_ckpt, add_device, add_shards, add_variant, data_path
from pipeline.shards.layout import SHARD_SPLITS
from pipeline.shards.reader import ShardStore

#: Resubmissions of a part whose worker was lost (the scheduler's own reschedules of a dead
#: worker's tasks come first). A part that raises is not resubmitted: it runs the same
#: scenarios through the same code, so it would raise again.
LOST_WORKER_RETRIES = 2
#: Losses of the worker or of the connection to it, as opposed to an error of the part.
LOST_WORKER = (KilledWorker, CommClosedError)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_variant(parser, lagged=True)
    parser.add_argument("--split", required=True, choices=SHARD_SPLITS)
    add_base_ckpt(parser)
    add_shards(parser)
    parser.add_argument("--out", type=Path, default=data_path("cache"),
                        help="cache root: writes <out>/<variant>/<split>.zarr (default "
                             "<data>/cache)")
    parser.add_argument("--agents", choices=sorted(TARGET_CATEGORIES), default=None,
                        help="targets: focal, or focal + scored (default: scored on train, "
                             "focal elsewhere)")
    parser.add_argument("--dtype", choices=EMBEDDING_DTYPES, default="float16",
                        help="dtype of the cached embeddings and mode queries")
    add_device(parser, default="auto", help="where each worker runs the base",
               per_worker=True)
    parser.add_argument("--scenarios-per-part", type=int, default=128,
                        help="scenarios per part (one Dask task, one writer)")
    parser.add_argument("--batch-edges", type=int, default=DEFAULT_BATCH_EDGES,
                        help="encoder edges per base forward, the memory budget (part of the "
                             "plan: fixes the floats; a larger window runs alone)")
    parser.add_argument("--windows-per-batch", type=int, default=None,
                        help="also cap the windows per base forward (default: no cap)")
    parser.add_argument("--build", choices=BUILDS, default="shared",
                        help="shared: each scenario's map and agent-steps encoded once for its M "
                             "frames (the default); plain: the whole base on every window, the "
                             "reference (the same tensors; recorded, and either cache serves)")
    parser.add_argument("--limit", type=int, default=None, help="first N eligible scenarios")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace a cache built from other inputs instead of refusing")
    add_cluster_arguments(parser)


def check_split(variant: Variant, split: str) -> None:
    """Refuse split/variant combinations that have no windows (50_60 reads test's future)."""
    if split == "test" and variant.needs_future:
        raise InputError(f"variant {variant.name} needs steps past the "
                         f"test split's {BENCHMARK_OBSERVED} observed ones; use 40_70 on test")


def plan_parts(shards: ShardStore, variant: Variant, per_part: int, limit: int | None
               ) -> list[tuple[int, ...]]:
    """Eligible scenarios (those with the variant's windows), in manifest order, cut into parts."""
    if per_part < 1:
        raise InputError(f"--scenarios-per-part must be positive, got {per_part}")
    eligible = list(dict.fromkeys(s for s, _ in shards.windows(variant, [variant.latest_step])))
    eligible = eligible[:limit]
    return [tuple(eligible[i:i + per_part]) for i in range(0, len(eligible), per_part)]


def open_root(path: Path, attrs: dict, overwrite: bool) -> zarr.Group:
    """Create the store, or reopen one built from the same inputs and plan (resume)."""
    if (path / "zarr.json").is_file():
        old = zarr.open_group(str(path), mode="r").attrs.asdict()
        diff = None if old.get("kind") == KIND else f"kind: {old.get('kind')!r} is no cache"
        diff = diff or first_difference(old, attrs, tuple(k for k in attrs if k != "complete"))
        if diff is None:
            return zarr.open_group(str(path), mode="r+")
        if not overwrite:
            raise CacheMismatchError(f"{path} was built from other inputs ({diff}); pass "
                                     "--overwrite to rebuild it")
        shutil.rmtree(path)
    root = zarr.open_group(str(path), mode="w", zarr_format=3)
    root.attrs.put(attrs)
    root.create_group("parts")
    return root


@dataclass
class CachePlan:
    """A store opened for (re)building and the tasks of its parts."""

    path: Path
    root: zarr.Group
    attrs: dict
    tasks: list[PartTask]
    first_scenarios: list[str] = field(default_factory=list)  # per task, for its errors


def default_agents(split: str) -> str:
    return "scored" if split == "train" else "focal"


@dataclass(frozen=True)
class CacheSpec:
    """One query cache: ``<out>/<variant>/<split>.zarr`` of ``base_ckpt`` over ``shards``."""

    variant: str
    split: str
    base_ckpt: Path
    shards: Path
    out: Path
    agents: str | None = None  # None: scored on train, focal elsewhere
    dtype: str = "float16"  # of the embeddings and mode queries
    device: str = "auto"  # resolved by each worker
    scenarios_per_part: int = 128
    batch_edges: int = DEFAULT_BATCH_EDGES
    windows_per_batch: int | None = None
    build: str = "shared"
    limit: int | None = None
    overwrite: bool = False
    cluster: ClusterSpec = ClusterSpec()

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> CacheSpec:
        names = [f.name for f in dataclasses.fields(cls) if f.name != "cluster"]
        return cls(**{n: getattr(args, n) for n in names}, cluster=ClusterSpec.from_args(args))


def plan_cache(spec: CacheSpec) -> CachePlan:
    """Check the inputs, open or create the store, and plan one task per part."""
    variant = get_variant(spec.variant)
    check_split(variant, spec.split)
    agents = spec.agents or default_agents(spec.split)
    # First, before the shards and the cluster: a base that cannot run the variant's windows
    # would otherwise fail in every task, after its forwards.
    _, base = load_frozen(spec.base_ckpt, variant)
    if base.kind != QCNET and spec.build != "shared":
        raise InputError(f"--build {spec.build}: {spec.base_ckpt} is an {base.kind} base, which "
                         "has one build (shared)")
    shards = ShardStore(spec.shards, spec.split)
    sha = sha256_file(spec.base_ckpt)
    plan = plan_parts(shards, variant, spec.scenarios_per_part, spec.limit)
    for name in ("batch_edges", "windows_per_batch"):
        if getattr(spec, name) is not None and getattr(spec, name) < 1:
            raise InputError(f"--{name.replace('_', '-')} must be positive, got "
                             f"{getattr(spec, name)}")
    shapes = field_shapes(variant, base, spec.split != "test")
    block = sample_block({k: field_dtype(k, spec.dtype).itemsize * math.prod(shapes[k])
                          for k in shapes if k in SAMPLE_FIELDS})
    attrs = {
        "kind": KIND,
        **provenance(variant, spec.split, sha, base.hparams, shards.fingerprint),
        "agents": agents,
        "dtype": spec.dtype,
        "limit": spec.limit,
        "scenarios_per_part": spec.scenarios_per_part,
        "windows_per_batch": spec.windows_per_batch,
        "batch_edges": spec.batch_edges,
        "build": spec.build,
        "sample_block": block,
        "num_parts": len(plan),
        "complete": False,
    }
    path = cache_path(spec.out, variant, spec.split)
    path.parent.mkdir(parents=True, exist_ok=True)
    root = open_root(path, attrs, spec.overwrite)
    shutil.rmtree(path / ".tmp", ignore_errors=True)  # parts of a killed run
    tasks = [PartTask(i, scenarios, str(spec.shards), spec.split, variant.name, str(path),
                      str(spec.base_ckpt), sha, agents, spec.dtype, spec.device,
                      spec.windows_per_batch, block, spec.cluster.threads_per_worker,
                      spec.batch_edges, spec.build)
             for i, scenarios in enumerate(plan)]
    first = [shards.scenario_ids[scenarios[0]] for scenarios in plan]
    return CachePlan(path, root, attrs, tasks, first)


def finish_cache(plan: CachePlan, summaries: list[dict]) -> dict:
    """Write the summary and ``complete: true`` (last); -> the final root attrs."""
    failures = [f for s in summaries for f in s["failures"]]
    if failures:  # before the store is marked complete: a store of nothing is no cache
        first = failures[0]
        check_losses(len(failures), sum(s["num_planned"] for s in summaries),
                     f"{first['scenario_id']} ({first['stage']}: {first['reason']})")
    part_samples = [s["num_samples"] for s in summaries]
    attrs = {**plan.attrs, "complete": True, "part_samples": part_samples,
             "num_samples": sum(part_samples),
             "num_scenes": sum(s["num_scenes"] for s in summaries), "failures": failures}
    plan.root.attrs.put(attrs)
    shutil.rmtree(plan.path / ".tmp", ignore_errors=True)
    return attrs


def _part_label(plan: CachePlan, task: PartTask) -> str:
    first = plan.first_scenarios[task.index] if plan.first_scenarios else "?"
    return (f"{plan.path} part {task.name} ({len(task.scenarios)} scenarios from "
            f"{first})")


def build_caches(client: Client, plans: Sequence[CachePlan]) -> list[tuple[dict, list[dict]]]:
    """Run the parts of every plan on ``client`` at once, then finish each cache.

    Returns, per plan, its final root attrs and its parts' summaries in part order.
    Raises ``StageError`` naming the part and its first scenario when a part raises (once:
    the other parts are cancelled), or when its worker is lost more than
    ``LOST_WORKER_RETRIES`` times.
    """
    summaries: list[dict[int, dict]] = [{} for _ in plans]
    owner: dict = {}  # future -> (plan index, task)
    lost: dict[tuple[int, int], int] = {}
    desc = (f"cache {plans[0].attrs['variant']}/{plans[0].attrs['split']}" if len(plans) == 1
            else f"cache {len(plans)} stores")
    with tqdm(total=sum(len(p.tasks) for p in plans), unit="part", desc=desc) as bar:
        for i, plan in enumerate(plans):
            futures = client.map(build_part, plan.tasks, key=[t.key for t in plan.tasks])
            for task, future in zip(plan.tasks, futures, strict=True):
                owner[future] = (i, task)
        pending = as_completed(list(owner))
        for future in pending:
            i, task = owner.pop(future)
            try:
                summary = future.result()
            except LOST_WORKER as err:
                key = (i, task.index)
                lost[key] = lost.get(key, 0) + 1
                if lost[key] > LOST_WORKER_RETRIES:
                    client.cancel(list(owner))
                    raise StageError(f"{_part_label(plans[i], task)}: its worker was lost "
                                     f"{lost[key]} times ({type(err).__name__}: {err})"
                                     ) from err
                retry = client.submit(build_part, task, key=f"{task.key}-retry{lost[key]}")
                owner[retry] = (i, task)
                pending.add(retry)
                continue
            except Exception as err:
                client.cancel(list(owner))
                raise StageError(f"{_part_label(plans[i], task)} failed: "
                                 f"{type(err).__name__}: {err}") from err
            summaries[i][summary["index"]] = summary
            bar.update(1)
            future.release()
    out = []
    for plan, done in zip(plans, summaries, strict=True):
        ordered = [done[i] for i in range(len(plan.tasks))]
        out.append((finish_cache(plan, ordered), ordered))
    return out


def print_summary(plan: CachePlan, attrs: dict, ordered: list[dict], seconds: float) -> None:
    """The skipped scenarios and one line of counts."""
    failures = attrs["failures"]
    for f in failures:
        print(f"  skipped {f['scenario_id']} ({f['stage']}): {f['reason']}")
    rebuilt = [s for s in ordered if s.get("rebuilt")]
    for s in rebuilt:
        print(f"  rebuilt part {part_name(s['index'])}: {s['rebuilt']}")
    reused = sum(s["reused"] for s in ordered)
    planned = sum(s["num_planned"] for s in ordered)
    print(f"cache-queries: {attrs['variant']}/{attrs['split']}: {attrs['num_samples']} samples "
          f"from {planned - len(failures)} scenarios in {len(ordered)} parts ({reused} reused"
          f"{f', {len(rebuilt)} rebuilt' if rebuilt else ''}), {len(failures)} skipped"
          f"{check_losses(len(failures), planned, '')}, {seconds:.1f} s -> {plan.path}")


def run(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    spec = CacheSpec.from_args(args)
    plan = plan_cache(spec)
    with dask_client(spec.cluster, spec.device) as client:
        [(attrs, ordered)] = build_caches(client, [plan])
    print_summary(plan, attrs, ordered, time.perf_counter() - started)
    return 0

"""``tempens cache-ensemble``: the query caches of K base checkpoints, on one Dask cluster.

Each (base, split) is one ``cache-queries`` plan with the options after ``--`` (the same for
every member, so their samples align), written under the member's own root
``<out>/<member name>``; the parts of all plans are independent Dask tasks submitted at once.
Like ``cache-queries``, a rerun resumes: finished parts are reused.

    tempens cache-ensemble --base-ckpts A/base.ckpt B/base.ckpt --out data/cache/ens \\
        --splits train val -- --variant 50_60 --shards data/shards --limit 100
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

from model.errors import InputError
from model.qcnet.checkpoint import check_base_variant, read_base_config
from model.variant import get_variant
from pipeline.cache import command as cache_queries
from pipeline.cluster import ClusterSpec, add_cluster_arguments, dask_client
from pipeline.ensemble.members import forwarded, member_cache_root
from pipeline.options import data_path
from pipeline.shards.layout import SHARD_SPLITS

#: Set per member and split here, or by this command's cluster options.
OWNED = ("--base-ckpt", "--split", "--out", "--scheduler", "--workers", "--threads-per-worker")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--base-ckpts", type=Path, nargs="+", required=True,
                        help="the members' base checkpoints")
    parser.add_argument("--out", type=Path, default=data_path("cache", "ens"),
                        help="ensemble cache root: a member's caches go to <out>/<member name>/")
    parser.add_argument("--splits", nargs="+", choices=SHARD_SPLITS, default=["train", "val"])
    add_cluster_arguments(parser)
    parser.add_argument("cache_args", nargs=argparse.REMAINDER,
                        help="after --: cache-queries options shared by every member "
                             "(--variant, --shards, --limit, ...)")


def member_specs(args: argparse.Namespace) -> list[cache_queries.CacheSpec]:
    """One cache spec per (member, split), members in the given order."""
    shared = forwarded(args.cache_args, OWNED, "cache-ensemble")
    parser = argparse.ArgumentParser(prog="tempens cache-ensemble -- (cache-queries options)")
    cache_queries.add_arguments(parser)
    # The shared options once, with placeholders for what each member and split sets.
    common = cache_queries.CacheSpec.from_args(parser.parse_args(
        [*shared, "--base-ckpt", "-", "--split", args.splits[0]]))
    roots = [member_cache_root(args.out, ckpt) for ckpt in args.base_ckpts]
    if len(set(roots)) < len(roots):
        raise InputError(f"a base is listed twice ({[r.name for r in roots]})")
    cluster = ClusterSpec.from_args(args)  # the workers' torch threads among them
    return [dataclasses.replace(common, base_ckpt=ckpt, split=split, out=root, cluster=cluster)
            for ckpt, root in zip(args.base_ckpts, roots, strict=True) for split in args.splits]


def run(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    members = member_specs(args)
    # Every base before any plan: planning one member opens its store and reads the shards.
    for spec in members:
        check_base_variant(read_base_config(spec.base_ckpt), get_variant(spec.variant),
                           spec.base_ckpt)
    plans = [cache_queries.plan_cache(spec) for spec in members]
    with dask_client(members[0].cluster, members[0].device) as client:
        results = cache_queries.build_caches(client, plans)
    seconds = time.perf_counter() - started
    for plan, (attrs, ordered) in zip(plans, results, strict=True):
        cache_queries.print_summary(plan, attrs, ordered, seconds)
    print(f"cache-ensemble: {len(args.base_ckpts)} bases x {len(args.splits)} splits in "
          f"{seconds:.0f} s -> {args.out}")
    return 0

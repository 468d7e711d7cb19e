"""``tempens submit``: the official AV2 submission for the test split (variant 40_70).

Only ``40_70`` reads nothing past step 49, the last one the test split has. The focal
agents' aggregated trajectories go from the latest frame's agent frame to the world frame,
with probabilities from the decoder's logits, and are written with av2's
``ChallengeSubmission`` and read back to validate.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from model.checkpoint import sha256_file
from model.variant import get_variant
from pipeline.cache.reader import QueryCache, expected_provenance
from pipeline.cache.store import cache_path
from pipeline.evaluate.baselines import softmax
from pipeline.evaluate.command import check_base, collect, focal_indices, load_decoders
from pipeline.evaluate.errors import EvaluationError
from pipeline.evaluate.submission import agent_to_world, write_submission
from pipeline.options import add_base_ckpt, add_cache, add_shards, add_variant


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # The test split has steps 0-49 only: 40_70 is the one variant that needs no more (the
    # command says so in one line for the others).
    add_variant(parser, default="40_70")
    add_cache(parser)
    add_shards(parser)
    add_base_ckpt(parser)
    parser.add_argument("--agg-ckpt", type=Path, required=True, help="the trained agg.ckpt")
    parser.add_argument("--out", type=Path, default=Path("reports/submission-40_70.parquet"))
    parser.add_argument("--batch-size", type=int, default=256)


def run(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    variant = get_variant(args.variant)
    if variant.needs_future:
        raise EvaluationError(f"variant {variant.name} observes steps the test split does not "
                              "have; submit with 40_70")
    base = check_base(args.base_ckpt, variant)
    expect = expected_provenance(args.base_ckpt, args.shards, "test", variant)
    cache = QueryCache(cache_path(args.cache, variant, "test"), expect)
    decoders = load_decoders([args.agg_ckpt], sha256_file(args.base_ckpt), variant, base=base)
    [name] = decoders
    indices = focal_indices(cache, args.batch_size)
    arrays = collect(cache, indices, decoders, args.batch_size)
    world = agent_to_world(arrays[f"{name}/traj"], arrays["origin"], arrays["heading"])
    prob = softmax(arrays[f"{name}/pi"])
    path = write_submission(args.out, variant, arrays["scenario_id"], arrays["track_id"],
                            world, prob)
    print(f"submit: {len(indices)} focal agents ({name}) validated with av2 in "
          f"{time.perf_counter() - started:.0f} s -> {path}")
    return 0

"""The ``tempens`` console script: one subcommand per pipeline stage.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``; modules are imported only when their subcommand runs, so
``tempens --help`` stays fast and one stage's heavy imports never slow another.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("pipeline.synth.command", "generate the synthetic AV2 world"),
    "synth-report": ("pipeline.synth.report", "statistics and gallery of the synthetic world"),
    "shards": ("pipeline.shards.command", "convert AV2 scenarios into streaming shards"),
    "bench-shards": ("pipeline.shards.bench", "benchmark shard preprocessing"),
    "train-base": ("model.train.command", "train the QCNet base model"),
    "train-bases": ("pipeline.ensemble.train_bases", "train K base instances as Dask tasks"),
    "base-outputs": ("model.export", "export base-model tensors in the parity layout"),
    "bench-model": ("model.bench", "benchmark the base model"),
    "cache-queries": ("pipeline.cache.command", "run the frozen base and cache its mode queries"),
    "bench-cache": ("pipeline.cache.bench", "benchmark the query cache"),
    "cache-ensemble": ("pipeline.ensemble.cache_ensemble", "cache the queries of K bases"),
    "train-agg": ("model.aggregation.command", "train the aggregation decoder from the cache"),
    "bench-agg": ("model.aggregation.bench", "benchmark aggregation training vs on-the-fly base"),
    "eval-val": ("pipeline.evaluate.command", "evaluate every method on val and write the report"),
    "submit": ("pipeline.evaluate.submit", "write the AV2 test submission (40_70)"),
    "replay": ("model.online.replay", "replay a scenario online and write a prediction GIF"),
    "bench-online": ("model.online.bench", "benchmark online single-frame vs TE latency"),
    "gpu-check": ("pipeline.gpu_check", "measure the GPU path on the shared fixtures, one JSON"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tempens", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in COMMANDS:
        build_parser().parse_args(argv)  # prints usage / error and exits
        return 2
    name, rest = argv[0], argv[1:]
    module = importlib.import_module(COMMANDS[name][0])
    parser = argparse.ArgumentParser(prog=f"tempens {name}", description=COMMANDS[name][1])
    module.add_arguments(parser)
    args = parser.parse_args(rest)
    return int(module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())

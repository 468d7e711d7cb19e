"""The ``tempens`` console script: one subcommand per pipeline stage.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``; modules are imported only when their subcommand runs, so
``tempens --help`` stays fast and one stage's heavy imports never slow another.

Errors: the project's own (``model.errors``) and the usual user mistakes (missing or
unreadable files) print as ``tempens <command>: error: <message>`` and exit with 2 for input
errors, 1 for failures; ``--debug`` (or ``TEMPENS_DEBUG=1``) shows their traceback instead.
Any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from model.errors import InputError, TempensError
from pipeline.options import DATA_ENV

COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("pipeline.synth.command", "generate the synthetic AV2 (or AV1) world"),
    "synth-report": ("pipeline.synth.report", "statistics and gallery of the synthetic world"),
    "shards": ("pipeline.shards.command", "convert AV2 scenarios into streaming shards"),
    "bench-shards": ("pipeline.bench.shards", "benchmark shard preprocessing"),
    "train-base": ("pipeline.train.command", "train the QCNet base model"),
    "diagnose-base": ("pipeline.train.diagnose", "how well a base's modes cover a split"),
    "train-bases": ("pipeline.ensemble.train_bases", "train K base instances as Dask tasks"),
    "base-outputs": ("pipeline.export", "export base-model tensors in the parity layout"),
    "bench-model": ("pipeline.bench.model", "benchmark the base model"),
    "bench-worlds": ("pipeline.bench.worlds",
                     "the base's training step on two worlds' shards, side by side"),
    "bench-bases": ("pipeline.bench.bases", "the two bases side by side: parameters, forward"),
    "cache-queries": ("pipeline.cache.command", "run the frozen base and cache its mode queries"),
    "bench-cache": ("pipeline.bench.cache", "benchmark the query cache"),
    "capacity": ("pipeline.bench.capacity",
                 "the full AV2's disk, CPU and GPU hours, from measured benchmark JSONs"),
    "bench-soak": ("pipeline.bench.soak",
                   "shards and cache at scale on a Dask cluster, killed halfway and rerun"),
    "cache-ensemble": ("pipeline.ensemble.cache_ensemble", "cache the queries of K bases"),
    "train-agg": ("pipeline.aggregation.command", "train the aggregation decoder from the cache"),
    "bench-agg": ("pipeline.bench.agg",
                  "benchmark aggregation training vs on-the-fly base"),
    "eval-val": ("pipeline.evaluate.command", "evaluate every method on val and write the report"),
    "eval-study": ("pipeline.study.command",
                   "study v3: each TempEns arm against its latest-only control, by seed"),
    "submit": ("pipeline.evaluate.submit", "write the AV2 test submission (40_70)"),
    "replay": ("pipeline.online.replay", "replay a scenario online and write a prediction GIF"),
    "bench-online": ("pipeline.bench.online", "benchmark online single-frame vs TE latency"),
    "gpu-check": ("pipeline.bench.gpu_check",
                  "measure the GPU path on the shared fixtures, one JSON"),
    "repro": ("pipeline.repro.command", "the reproduction study end to end (docs/repro.md)"),
    "compare-reports": ("pipeline.repro.compare",
                        "a fresh run's eval reports against the committed ones, row by row"),
}


class OneLineParser(argparse.ArgumentParser):
    """A parser whose option errors are one line, like every other error (``--help`` shows
    the usage)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="tempens", description=__doc__.splitlines()[0])
    parser.add_argument("--data", metavar="DIR",
                        help="root of every default path (default: $TEMPENS_DATA, else data)")
    parser.add_argument("--debug", action="store_true", help="show errors' tracebacks")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


#: Missing or unreadable inputs; any other OSError (a full disk, a lost connection) is a
#: failure of the stage.
_INPUT_OS_ERRORS = (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError)
#: Lines of a message shown; the rest is what --debug is for.
_MESSAGE_LINES = 2


def exit_code(err: BaseException) -> int | None:
    """The exit status ``tempens`` reports ``err`` with, or None for a bug (traceback)."""
    if isinstance(err, TempensError):
        return err.exit_code
    if isinstance(err, _INPUT_OS_ERRORS):
        return InputError.exit_code
    if isinstance(err, OSError):
        return 1
    return None


def error_message(err: BaseException) -> str:
    if isinstance(err, OSError) and err.filename is not None and err.strerror:
        text = f"{err.filename}: {err.strerror}"
    else:
        text = str(err).strip() or type(err).__name__
    return "\n".join(text.splitlines()[:_MESSAGE_LINES])


def command_parser(name: str) -> argparse.ArgumentParser:
    """The parser of one subcommand: its module's options, then ``--debug``."""
    parser = OneLineParser(prog=f"tempens {name}", description=COMMANDS[name][1])
    importlib.import_module(COMMANDS[name][0]).add_arguments(parser)
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of an error (or set TEMPENS_DEBUG=1)")
    return parser


def leading_options(argv: list[str]) -> tuple[bool, list[str]]:
    """The options before the command: ``--debug``, and ``--data DIR``, which sets the data
    root (``pipeline.options``) in the environment so that child processes inherit it;
    -> (debug, the rest)."""
    debug = False
    while argv and argv[0] in ("--debug", "--data"):
        if argv[0] == "--debug":
            debug, argv = True, argv[1:]
            continue
        if len(argv) < 2:
            build_parser().error("--data needs a directory")
        os.environ[DATA_ENV], argv = argv[1], argv[2:]
    return debug, argv


def main(argv: list[str] | None = None, report_errors: bool | None = None) -> int:
    """Run one subcommand; -> its exit status.

    ``report_errors`` (default: when ``argv`` is None, i.e. as the console script) turns the
    errors ``exit_code`` knows into one printed line and their status; a caller that passes
    ``argv`` gets the exceptions themselves.
    """
    report_errors = argv is None if report_errors is None else report_errors
    argv = sys.argv[1:] if argv is None else argv
    debug, argv = leading_options(argv)
    if not argv or argv[0] not in COMMANDS:
        build_parser().parse_args(argv)  # prints usage / error and exits
        return 2
    name, rest = argv[0], argv[1:]
    module = importlib.import_module(COMMANDS[name][0])
    args = command_parser(name).parse_args(rest)
    debug = debug or args.debug or os.environ.get("TEMPENS_DEBUG", "") not in ("", "0")
    raw = debug or not report_errors
    try:
        return int(module.run(args) or 0)
    except SystemExit as stop:
        # A stage that still stops with a message (the shard stage's own checks): the same
        # format, without repeating the stage's name.
        if raw or not isinstance(stop.code, str):
            raise
        print(f"tempens {name}: error: {stop.code.removeprefix(f'{name}: ')}", file=sys.stderr)
        return InputError.exit_code
    except Exception as err:
        code = exit_code(err)
        if code is None or raw:
            raise
        print(f"tempens {name}: error: {error_message(err)}", file=sys.stderr)
        return code


if __name__ == "__main__":
    sys.exit(main())

"""The Makefile's chains call the commands as their parsers take them (``make -n``)."""

from __future__ import annotations

import shlex
import subprocess
from pathlib import Path

import pytest

from pipeline.cli import command_parser

ROOT = Path(__file__).resolve().parents[1]


def tempens_lines(target: str) -> list[list[str]]:
    """The argument lists of every ``tempens`` call ``make -n target`` prints."""
    out = subprocess.run(["make", "-n", "--no-print-directory", target], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout
    calls = []
    for line in out.replace("\\\n", " ").splitlines():
        words = shlex.split(line.replace("$split", "train").replace("; do", " ; do"))
        while "tempens" in " ".join(words):
            start = next(i for i, w in enumerate(words) if w.endswith("/tempens"))
            rest = words[start + 1:]
            stop = next((i for i, w in enumerate(rest) if w in (";", "||", "&&")), len(rest))
            calls.append(rest[:stop])
            words = rest[stop:]
    return calls


@pytest.mark.parametrize("target", ["demo-av1"])
def test_every_call_of_the_chain_parses(target):
    calls = tempens_lines(target)
    assert [c[0] for c in calls] == ["synth", "shards", "train-base", "cache-queries",
                                     "train-agg", "train-agg", "eval-val"]
    for name, *args in calls:
        command_parser(name).parse_args(args)  # exits (a SystemExit) on an unknown option


def test_make_repro_runs_protocol_v2_by_default():
    """The README's headline is v2's, so ``make repro`` and ``tempens repro`` run it."""
    (call,) = tempens_lines("repro")
    assert call[:3] == ["repro", "--profile", "v2"]
    assert command_parser("repro").parse_args([]).profile == "v2"


def test_the_demo_runs_the_demo_profile_and_its_check_compares_with_the_committed_report():
    (demo,) = tempens_lines("demo")
    assert demo[:3] == ["repro", "--profile", "demo"] and "--retrain-base" not in demo
    (scratch,) = tempens_lines("demo-from-scratch")
    assert scratch[:3] == ["repro", "--profile", "demo"] and "--retrain-base" in scratch
    run, compare = tempens_lines("demo-check")
    assert run[:3] == ["repro", "--profile", "demo"] and compare[0] == "compare-reports"
    committed = compare[compare.index("--committed") + 1]
    assert committed == demo[demo.index("--out") + 1]  # the folder `make demo` writes
    assert run[run.index("--out") + 1] == compare[compare.index("--fresh") + 1]
    for name, *args in (demo, scratch, run, compare):
        command_parser(name).parse_args(args)


@pytest.mark.parametrize("carved", [True, False])
def test_make_cache_queries_caches_select_when_the_shards_have_it(tmp_path, carved):
    if carved:
        (tmp_path / "select").mkdir()
        (tmp_path / "select" / "manifest.json").write_text("{}")
    out = subprocess.run(["make", "--no-print-directory", "cache-queries", "TEMPENS=echo",
                          f"SHARDS={tmp_path}", "STAMP="], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout
    calls = [line.split() for line in out.splitlines() if line.startswith("cache-queries")]
    splits = [c[c.index("--split") + 1] for c in calls]
    assert splits == (["train", "select", "val"] if carved else ["train", "val"])
    for call in calls:
        command_parser("cache-queries").parse_args(call[1:])


def test_make_shards_carves_select_so_the_later_stages_choose_on_it():
    """`make shards` carves `select` from train, so `make cache-queries` caches it and
    `make train-agg` (and train-base) choose their epoch on it, not on val."""
    (call,) = tempens_lines("shards")
    assert float(call[call.index("--select-fraction") + 1]) > 0
    command_parser("shards").parse_args(call[1:])


def test_make_bench_soak_calls_the_soak_as_its_parser_takes_it():
    [(name, *args)] = tempens_lines("bench-soak")
    assert name == "bench-soak"
    parsed = command_parser(name).parse_args(args)
    assert parsed.scenarios == 20_000 and parsed.workers == 2 and parsed.kill_at == 0.5

"""Every ``tempens`` command once through the console script, on tiny inputs.

The benches run this way in ``tests/pipeline/bench``; every other command runs here, in one
chain in a tmp folder: a synthetic world of 8 scenarios, its shards (with a carved select
split), a tiny 40_70 base (``submit`` takes only 40_70) with its caches, decoder, report,
submission and replay, and two tiny 50_60 bases (``base-outputs`` takes only 50/60) with
their ensemble cache. ``test_every_command_runs_through_the_console_script`` fails when a
command joins ``pipeline.cli.COMMANDS`` without such a run.

Most stages are tested in-process elsewhere; what only a subprocess shows is the console
script itself: its entry point, each command's imports and options from a cold start, its
exit status and its last line.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zarr
from av2_testing import tiny_base_config
from PIL import Image
from shared_fixtures import AV2_FIXTURES, require

from model.aggregation.checkpoint import load_aggregation
from model.checkpoint import sha256_file
from model.qcnet.checkpoint import load_base
from model.qcnet.config import QCNetConfig
from model.variant import V40_70, V50_60, Variant
from pipeline.cli import COMMANDS
from pipeline.ensemble.members import member_cache_root
from pipeline.export import OUTPUT_KEYS
from pipeline.repro.profiles import TINY

SCRIPT = Path(sys.executable).with_name("tempens")
BENCH_TESTS = Path(__file__).resolve().parent / "pipeline" / "bench"
SEED = 7
#: Seed 7 carves 2 of the 4 train scenarios into select: both splits keep two.
COUNTS = {"train": 4, "val": 2, "test": 2}
SEEDS = (1, 2)  # the train-bases members
#: Commands at a time: the suite's 2 cores. Most of a run is its cold start (imports), and a
#: Dask stage's own process mostly waits on the cluster's workers.
PARALLEL = 2
STEP_TIMEOUT = 300.0

#: An argument the chain knows only once an earlier command ran (a scenario's generated id).
Arg = str | Path | Callable[[], Path]


@dataclass(frozen=True)
class Tree:
    """Where the chain reads and writes, all under ``root``."""

    root: Path

    @property
    def av2(self) -> Path:
        return self.root / "av2"

    @property
    def gallery(self) -> Path:
        return self.root / "report" / "gallery.png"

    @property
    def shards(self) -> Path:
        return self.root / "shards"

    @property
    def base(self) -> Path:
        """The 40_70 base's run folder."""
        return self.root / "base"

    @property
    def base_ckpt(self) -> Path:
        return self.base / "base.ckpt"

    @property
    def diagnosis(self) -> Path:
        return self.root / "diagnose.json"

    @property
    def bases(self) -> Path:
        return self.root / "bases"

    def member(self, seed: int) -> Path:
        """A train-bases member's base.ckpt (the run folder train-base names by default)."""
        return self.bases / f"base-50_60-small-s{seed}" / "base.ckpt"

    @property
    def base_outputs(self) -> Path:
        return self.root / "base-outputs"

    @property
    def cache(self) -> Path:
        return self.root / "cache"

    def store(self, split: str) -> Path:
        return self.cache / V40_70.name / f"{split}.zarr"

    @property
    def ensemble(self) -> Path:
        return self.root / "ens"

    @property
    def agg(self) -> Path:
        return self.root / "agg"

    @property
    def agg_ckpt(self) -> Path:
        return self.agg / "agg.ckpt"

    @property
    def control_ckpt(self) -> Path:
        return self.root / "agg-latest" / "agg.ckpt"

    @property
    def study(self) -> Path:
        return self.root / "study"

    @property
    def reports(self) -> Path:
        return self.root / "eval"

    @property
    def comparison(self) -> Path:
        return self.root / "compare.json"

    @property
    def submission(self) -> Path:
        return self.root / "submission" / "submission.parquet"

    @property
    def gif(self) -> Path:
        return self.root / "replay" / "replay.gif"

    @property
    def repro(self) -> Path:
        return self.root / "repro"

    def val_scenario(self) -> Path:
        """The first generated val scenario (its id is the world's, known after synth)."""
        return min((self.av2 / "val").iterdir())


@dataclass(frozen=True)
class Step:
    """One console-script run: ``tempens <argv>`` once the steps ``after`` succeeded, and
    the last line it prints: ``summary`` (default ``<command>:``), naming ``names``."""

    label: str  # unique: cache-queries runs once per split
    argv: tuple[Arg, ...]  # the command first
    after: tuple[str, ...] = ()
    summary: str | None = None
    names: Path | None = None

    @property
    def command(self) -> str:
        return str(self.argv[0])

    def command_line(self) -> list[str]:
        return [str(SCRIPT), *(str(a() if callable(a) else a) for a in self.argv)]


@dataclass
class Run:
    """What a step did: its exit status (None: not run), output and wall time."""

    step: Step
    code: int | None = None
    stdout: str = ""
    stderr: str = ""
    seconds: float = 0.0
    reason: str = ""  # why it did not run, or was stopped

    def describe(self) -> str:
        return (f"tempens {' '.join(self.step.command_line()[1:])}\nexit {self.code} "
                f"{self.reason}\n--- stdout\n{self.stdout[-2000:]}\n--- stderr\n"
                f"{self.stderr[-4000:]}")


def tiny_sets(variant: Variant) -> list[str]:
    """``--set`` options turning ``small`` into the suite's tiny base (``tiny_base_config``),
    so that the console script trains the configuration the in-process tests use."""
    tiny, small = tiny_base_config(variant), QCNetConfig.for_variant(variant, "small")
    return [arg for name in tiny.differences(small)
            for arg in ("--set", f"{name}={getattr(tiny, name)}")]


def chain(t: Tree) -> list[Step]:
    """The steps, each after those whose outputs it reads; listed in the order they start
    when several are ready (the longest path first)."""
    trainer = ("--num-workers", "0", "--accelerator", "cpu", "--devices", "1")

    def base(variant: Variant) -> tuple[Arg, ...]:
        return ("--variant", variant.name, "--config", "small", *tiny_sets(variant),
                "--shards", t.shards, "--epochs", "1", "--batch-size", "4",
                "--max-train-windows", "8", "--max-val-windows", "4")

    cached = ("--variant", "40_70", "--base-ckpt", t.base_ckpt, "--shards", t.shards,
              "--out", t.cache, "--device", "cpu")
    members = tuple(t.member(s) for s in SEEDS)
    decoder = ("--variant", "40_70", "--cache", t.cache, "--shards", t.shards,
               "--base-ckpt", t.base_ckpt)
    return [
        Step("synth", ("synth", "--out", t.av2, "--seed", str(SEED), "--batch-size", "4",
                       *(a for s, n in COUNTS.items() for a in (f"--{s}", str(n)))),
             names=t.av2),
        Step("shards", ("shards", "--root", t.av2, "--out", t.shards, "--splits", *COUNTS,
                        "--select-fraction", "0.5"), after=("synth",), names=t.shards),
        Step("train-base", ("train-base", *base(V40_70), "--out", t.base,
                            "--select-split", "select", *trainer),
             after=("shards",), names=t.base_ckpt),
        # train-agg picks its epoch on val, so no select cache is needed.
        *(Step(f"cache-queries-{split}", ("cache-queries", *cached, "--split", split),
               after=("train-base",), names=t.store(split))
          for split in ("train", "val", "test")),
        Step("train-agg", ("train-agg", "--variant", "40_70", "--agg", "add",
                           "--cache", t.cache, "--base-ckpt", t.base_ckpt, "--out", t.agg,
                           "--epochs", "1", "--batch-size", "32", "--select-split", "val",
                           *trainer),
             after=("cache-queries-train", "cache-queries-val"), names=t.agg_ckpt),
        # The same recipe fed the latest frame alone: the control eval-study pairs it with.
        Step("train-agg-latest", ("train-agg", "--variant", "40_70", "--agg", "add",
                                  "--cache", t.cache, "--base-ckpt", t.base_ckpt, "--out",
                                  t.control_ckpt.parent, "--input", "latest", "--epochs", "1",
                                  "--batch-size", "32", "--select-split", "val", *trainer),
             after=("cache-queries-train", "cache-queries-val"), names=t.control_ckpt),
        Step("eval-study", ("eval-study", *decoder, "--split", "val", "--decoders", t.agg_ckpt,
                            t.control_ckpt, "--frames", "1", "--out", t.study,
                            "--n-resamples", "20", "--workers", "1"),
             after=("train-agg", "train-agg-latest"), names=t.study / "study-40_70-val.json"),
        Step("train-bases", ("train-bases", "--seeds", *map(str, SEEDS), "--out-root", t.bases,
                             "--", *base(V50_60), *trainer),
             after=("shards",), summary="train-bases: 2 of 2 members", names=t.bases),
        Step("cache-ensemble", ("cache-ensemble", "--base-ckpts", *members,
                                "--out", t.ensemble, "--splits", "val", "--",
                                "--variant", "50_60", "--shards", t.shards, "--device", "cpu"),
             after=("train-bases",), names=t.ensemble),
        Step("eval-val", ("eval-val", *decoder, "--split", "val", "--agg-ckpts", t.agg_ckpt,
                          "--name", "console", "--av2-root", t.av2, "--out", t.reports,
                          "--device", "cpu", "--num-figures", "1", "--n-resamples", "20"),
             after=("train-agg",), names=t.reports / "console.json"),
        # A report against itself: every figure within the tolerance (make demo-check).
        Step("compare-reports", ("compare-reports", "--committed", t.reports, "--fresh",
                                 t.reports, "--out", t.comparison),
             after=("eval-val",), names=t.comparison),
        Step("submit", ("submit", *decoder, "--agg-ckpt", t.agg_ckpt,
                        "--out", t.submission),
             after=("train-agg", "cache-queries-test"), names=t.submission),
        Step("replay", ("replay", "--scenario", t.val_scenario, "--base-ckpt", t.base_ckpt,
                        "--agg-ckpt", t.agg_ckpt, "--first", "39", "--last", "40",
                        "--threads", "1", "--device", "cpu", "--out", t.gif),
             after=("train-agg",), names=t.gif),
        # Only a stage: the whole tiny study runs in-process in tests/pipeline/test_repro.py.
        Step("repro", ("repro", "--profile", "tiny", "--work", t.repro,
                       "--out", t.root / "repro-report", "--until", "synth"),
             summary="repro: stopped after synth"),
        Step("synth-report", ("synth-report", "--root", t.av2, "--fixtures", AV2_FIXTURES,
                              "--out", t.gallery, "--max-scenarios", "2", "--gallery", "1"),
             after=("synth",), summary="gallery:", names=t.gallery),
        Step("diagnose-base", ("diagnose-base", "--base-ckpt", t.base_ckpt,
                               "--variant", "40_70", "--shards", t.shards, "--split", "select",
                               "--out", t.diagnosis),
             after=("train-base",), names=t.base_ckpt),
        Step("base-outputs", ("base-outputs", "--ckpt", members[0], "--root", t.av2,
                              "--split", "val", "--out", t.base_outputs, "--limit", "1"),
             after=("train-bases",), names=t.base_outputs),
    ]


def run_chain(steps: list[Step], root: Path, env: dict[str, str]) -> dict[str, Run]:
    """Run ``steps``, up to ``PARALLEL`` at a time, each once those it needs succeeded (a
    step after a failed one is not run: its own error would only repeat the cause)."""
    logs = root / "logs"
    logs.mkdir(parents=True)
    runs = {s.label: Run(s) for s in steps}
    pending, running = list(steps), {}
    while pending or running:
        for step in list(pending):
            failed = [d for d in step.after if runs[d].code not in (None, 0)
                      or runs[d].reason]
            if failed:
                pending.remove(step)
                runs[step.label].reason = f"not run: {', '.join(failed)} failed"
            elif len(running) < PARALLEL and all(runs[d].code == 0 for d in step.after):
                pending.remove(step)
                out, err = logs / f"{step.label}.out", logs / f"{step.label}.err"
                with out.open("w") as o, err.open("w") as e:
                    proc = subprocess.Popen(step.command_line(), stdout=o, stderr=e,
                                            cwd=root, env=env, text=True)
                running[step.label] = (proc, time.perf_counter())
        time.sleep(0.2)
        for label, (proc, started) in list(running.items()):
            run = runs[label]
            if proc.poll() is None and time.perf_counter() - started < STEP_TIMEOUT:
                continue
            if proc.poll() is None:
                proc.kill()
                run.reason = f"killed after {STEP_TIMEOUT:.0f} s"
            run.code, run.seconds = proc.wait(), time.perf_counter() - started
            run.stdout = (logs / f"{label}.out").read_text()
            run.stderr = (logs / f"{label}.err").read_text()
            del running[label]
    return runs


@pytest.fixture(scope="module")
def tree(tmp_path_factory: pytest.TempPathFactory) -> Tree:
    require("av2-fixtures")  # synth-report compares with the real scenarios
    return Tree(tmp_path_factory.mktemp("console"))


@pytest.fixture(scope="module")
def runs(tree: Tree, scheduler: str) -> dict[str, Run]:
    """Every step of ``chain``, run once for the module.

    Every Dask stage, those that repro runs too, finds the suite's cluster through
    DASK_SCHEDULER_ADDRESS instead of starting its own (seconds each); the data root is the
    tmp folder, so that no default path reaches the repository's data."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "DASK_SCHEDULER_ADDRESS": scheduler,
           "TEMPENS_DATA": str(tree.root / "data")}
    return run_chain(chain(tree), tree.root, env)


def zarr_attrs(store: Path) -> dict:
    """The attributes of a cache store's root group."""
    return dict(zarr.open(str(store), mode="r").attrs)


def check_synth(t: Tree) -> None:
    assert json.loads((t.av2 / "synth.json").read_text())["counts"] == COUNTS
    for split, count in COUNTS.items():
        assert len([p for p in (t.av2 / split).iterdir() if p.is_dir()]) == count


def check_synth_report(t: Tree) -> None:
    with Image.open(t.gallery) as image:
        assert image.format == "PNG" and min(image.size) > 0


def check_shards(t: Tree) -> None:
    counts = {split: json.loads((t.shards / split / "manifest.json").read_text())
              ["num_scenarios"] for split in ("train", "select", "val", "test")}
    assert counts == {"train": 2, "select": 2, "val": 2, "test": 2}


def check_train_base(t: Tree) -> None:
    load_base(t.base_ckpt, expected=tiny_base_config(V40_70))  # the --set overrides kept
    summary = json.loads((t.base / "metrics.json").read_text())
    assert summary["select_split"] == "select" and len(summary["per_epoch"]) == 1


def check_diagnose_base(t: Tree) -> None:
    report = json.loads(t.diagnosis.read_text())
    assert (report["split"], report["variant"]) == ("select", "40_70")
    assert report["bases"][str(t.base_ckpt)]["agents"] > 0


def check_train_bases(t: Tree) -> None:
    for seed in SEEDS:
        load_base(t.member(seed), expected=tiny_base_config(V50_60))
    assert len({sha256_file(t.member(s)) for s in SEEDS}) == len(SEEDS)  # seeds differ


def check_base_outputs(t: Tree) -> None:
    (path,) = t.base_outputs.glob("*.npz")
    with np.load(path) as arrays:
        assert set(OUTPUT_KEYS) <= set(arrays.files)
        assert np.isfinite(arrays["pi"]).all()


def check_cache_queries(t: Tree) -> None:
    for split in ("train", "val", "test"):
        attrs = zarr_attrs(t.store(split))
        assert attrs["complete"] and attrs["num_samples"] > 0
        assert (attrs["variant"], attrs["split"]) == ("40_70", split)
        assert attrs["base_sha256"] == sha256_file(t.base_ckpt)


def check_cache_ensemble(t: Tree) -> None:
    samples = set()
    for ckpt in (t.member(s) for s in SEEDS):
        attrs = zarr_attrs(member_cache_root(t.ensemble, ckpt) / "50_60" / "val.zarr")
        assert attrs["complete"] and attrs["base_sha256"] == sha256_file(ckpt)
        samples.add(attrs["num_samples"])
    assert len(samples) == 1 and samples != {0}  # aligned members


def check_train_agg(t: Tree) -> None:
    _, card = load_aggregation(t.agg_ckpt, expect_base_sha=sha256_file(t.base_ckpt))
    assert (card.agg, card.variant, card.select_split) == (
        "add", "40_70", "val")


def check_eval_study(t: Tree) -> None:
    summary = json.loads((t.study / "study-40_70-val.json").read_text())
    refine = summary["scored"]["arms"]["refine"]
    assert refine["seeds"] == [2023] and set(refine["frames"]) == {"1", "10"}
    assert summary["focal"]["agents"] == COUNTS["val"]  # one focal agent per scenario
    assert (t.study / "study-40_70-val.md").read_text().startswith("## Study v3, 40_70")


def check_eval_val(t: Tree) -> None:
    report = json.loads((t.reports / "console.json").read_text())
    assert "learned_add" in report["methods"] and report["variant"]["name"] == "40_70"
    assert (t.reports / "console.md").read_text().strip()
    assert all(Path(f).is_file() for f in report["figures"])


def check_compare_reports(t: Tree) -> None:
    result = json.loads(t.comparison.read_text())
    assert result["rows"] and all(r["ok"] for r in result["rows"]) and not result["mismatches"]
    assert {r["method"] for r in result["rows"]} >= {"single_frame", "learned_add"}


def check_submit(t: Tree) -> None:
    from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

    with warnings.catch_warnings():  # av2 0.3.6 calls a deprecated pandas API
        warnings.simplefilter("ignore")
        predictions = ChallengeSubmission.from_parquet(t.submission).predictions
    assert len(predictions) == COUNTS["test"]  # one focal agent per scenario


def check_replay(t: Tree) -> None:
    with Image.open(t.gif) as gif:
        assert gif.format == "GIF" and gif.n_frames == 2


def check_repro(t: Tree) -> None:
    assert set(json.loads((t.repro / "stages.json").read_text())) == {"synth"}
    counts = json.loads((t.repro / "av2-synth" / "synth.json").read_text())["counts"]
    assert counts == {"train": TINY.train, "val": TINY.val, "test": 0}


CHECKS: dict[str, Callable[[Tree], None]] = {
    "synth": check_synth, "synth-report": check_synth_report, "shards": check_shards,
    "train-base": check_train_base, "diagnose-base": check_diagnose_base,
    "train-bases": check_train_bases, "base-outputs": check_base_outputs,
    "cache-queries": check_cache_queries, "cache-ensemble": check_cache_ensemble,
    "train-agg": check_train_agg, "eval-val": check_eval_val, "eval-study": check_eval_study,
    "submit": check_submit, "replay": check_replay, "repro": check_repro,
    "compare-reports": check_compare_reports,
}


def chained_commands() -> set[str]:
    """The commands ``chain`` runs (its argv does not depend on where)."""
    return {step.command for step in chain(Tree(Path("tmp")))}


def bench_commands() -> set[str]:
    """The commands the bench tests run through their ``tempens`` fixture."""
    call = re.compile(r"""\btempens\(\s*["']([a-z][a-z0-9-]*)["']""")
    return {name for path in sorted(BENCH_TESTS.glob("test_*.py"))
            for name in call.findall(path.read_text())}


@pytest.mark.parametrize("command", sorted(CHECKS))
def test_command_runs_through_the_console_script(command: str, runs: dict[str, Run],
                                                 tree: Tree) -> None:
    mine = [run for run in runs.values() if run.step.command == command]
    assert mine, f"the chain does not run {command}"
    for run in mine:
        print(f"{run.step.label}: {run.seconds:.1f} s")
        assert run.code == 0 and not run.reason, run.describe()
        assert "Traceback" not in run.stderr + run.stdout, run.describe()
        last = run.stdout.strip().splitlines()[-1]
        assert last.startswith(run.step.summary or f"{command}:"), last
        if run.step.names is not None:
            assert str(run.step.names) in last, last
    CHECKS[command](tree)


def test_every_command_runs_through_the_console_script() -> None:
    benches = bench_commands()
    assert benches, f"no tempens(...) call found under {BENCH_TESTS}"
    covered = chained_commands() | benches
    assert covered == set(COMMANDS), (
        f"no console-script run for {sorted(set(COMMANDS) - covered)}; "
        f"not commands: {sorted(covered - set(COMMANDS))}")
    assert set(CHECKS) == chained_commands()

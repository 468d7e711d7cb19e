"""``tempens repro``: the reproduction study end to end (``docs/repro.md``), then its report.

Each stage is one ``tempens`` command run as a child process with one intra-op thread (torch's
default of one per core oversubscribes a 2-core machine). A stage that finished is recorded
in ``<work>/stages.json`` with its wall time and is not run again while its output exists;
a stage that was interrupted runs again and the command resumes its own partial work. So a
second ``make repro`` only rebuilds the report.
"""

from __future__ import annotations

import argparse
import filecmp
import json
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from model.checkpoint import CheckpointError, read_checkpoint, sha256_file
from model.errors import InputError, StageError
from pipeline.aggregation.command import TrainAggSpec
from pipeline.cache.command import CacheSpec
from pipeline.files import atomic_copy, atomic_write
from pipeline.options import AV2_FIXTURES, data_path
from pipeline.repro.arms import arm_stages, eval_val_stage, keep_decoder, write_arms_study
from pipeline.repro.curves import write_curves
from pipeline.repro.profiles import PROFILES, REPO_ROOT, Profile, VariantRun
from pipeline.repro.stage import Stage
from pipeline.shards.command import ShardSpec
from pipeline.shards.layout import SELECT_SPLIT
from pipeline.synth.command import SynthSpec
from pipeline.synth.report import SynthReportSpec
from pipeline.train.command import TrainBaseSpec
from pipeline.train.diagnose import DiagnoseSpec

SCORED_SPLIT = "val"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profile", default="v2", choices=sorted(PROFILES),
                        help="the study: v2 (protocol v2), v3 (study v3), v4 (study v4, the "
                             "av2-like world), av1 (study AV1, Table VIII), cpu (version 1 "
                             "on 2 cores), gpu (version 1's larger study), demo, tiny* (tests)")
    parser.add_argument("--work", type=Path, default=None,
                        help="world, shards, caches, checkpoints (default <data>/repro/<profile>)")
    parser.add_argument("--out", type=Path, default=None,
                        help="report folder (default reports/repro, reports/repro-<profile>)")
    parser.add_argument("--variants", nargs="+", default=None,
                        help="run only these variants' parts (default: the profile's all)")
    parser.add_argument("--until", default=None,
                        help="stop after the stage of this name (see --list)")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                        help="single-process stages (the decoders) run this many at a time "
                             "(default: one per core)")
    parser.add_argument("--retrain-base", action="store_true",
                        help="train the base with the profile's recipe instead of starting "
                             "from the shipped one (make repro-base)")
    parser.add_argument("--seeds", action="store_true",
                        help="run the base recipe's seed table instead (the profile's "
                             "seed_table through each base's schedule, then the seed rule)")
    parser.add_argument("--save-state", action="store_true",
                        help="copy each base training's last state and logs to its "
                             "committed folder under data/weights (to commit at the end of a "
                             "sitting), then exit")
    parser.add_argument("--list", action="store_true", help="print the stages and exit")


def decoder_runs(run: VariantRun) -> list[tuple[str, str, dict[str, str]]]:
    """(name suffix, aggregation, the TrainAggSpec fields it sets) of each decoder of a run."""
    out = []
    for agg in run.aggs:
        inits = run.cross_attn_inits if agg == "cross_attn" else ("standard",)
        for init in inits:
            # The zero-init cross_attn run keeps the protocol's first name.
            suffix = agg if agg != "cross_attn" or init == "zero" else f"{agg}-{init}"
            out.append((suffix, agg, {"agg_init": init}))
    if run.control_agg is not None:
        out.append((f"latest-{run.control_agg}", run.control_agg, {"input": "latest"}))
    return out


def base_folder(run: VariantRun, work: Path, retrain: bool = False) -> Path:
    """Where a run's ``base.ckpt`` and ``metrics.json`` are: the shipped base's folder, or
    the study's own training run."""
    if run.shipped is not None and not retrain:
        return run.shipped.path.parent
    return work / "checkpoints" / f"base-{run.variant}"


def check_shipped(runs: list[VariantRun]) -> None:
    """Raise ``InputError`` unless every shipped base is there with the protocol's sha256."""
    for run in runs:
        if run.shipped is None:
            continue
        path = run.shipped.path
        if not path.is_file():
            raise InputError(f"{path}: the shipped {run.variant} base is missing "
                             f"(git checkout it, or pass --retrain-base)")
        digest = sha256_file(path)
        if digest != run.shipped.sha256:
            raise InputError(f"{path}: sha256 {digest[:12]}... is not the shipped base's "
                             f"{run.shipped.sha256[:12]}... (restore it, or pass --retrain-base)")


def base_spec(profile: Profile, run: VariantRun, shards: Path, out: Path, seed: int,
              epochs: int, resume_from: Path | None, epoch_seeds: bool = False
              ) -> TrainBaseSpec:
    """The profile's base recipe for one run folder. An interrupted stage continues from its
    own last epoch (``--resume``), a bare machine from ``resume_from`` (a committed state)."""
    return TrainBaseSpec(
        shards, variant=run.variant, base=profile.base_kind, config=profile.base_config,
        out=out, seed=seed,
        epochs=epochs, batch_size=profile.base_batch_size, max_train_windows=run.base_windows,
        train_agents=profile.base_train_agents, warmup=profile.base_warmup,
        clip=profile.base_clip, open_shards=profile.base_open_shards or 8,
        select_split=SELECT_SPLIT, accelerator=profile.accelerator,
        devices=str(profile.base_devices), resume=True, resume_from=resume_from,
        epoch_seeds=epoch_seeds)


def committed_state(run: VariantRun) -> Path | None:
    """The base training's state committed by an earlier sitting, if one was: the first
    sitting of a study has none yet, and trains from scratch."""
    state = REPO_ROOT / run.resume_from if run.resume_from else None
    return state if state is not None and state.is_file() else None


def committed_seed_state(profile: Profile, variant: str, seed: int, epochs: int) -> Path:
    """Where a sitting commits a seed run's phase (its ``last.ckpt`` and logs)."""
    return REPO_ROOT / "data" / "weights" / f"{profile.name}-seed-{variant}-s{seed}-e{epochs}"


def seed_stages(profile: Profile, work: Path, out: Path, run: VariantRun) -> list[Stage]:
    """The seed table of the base recipe (``repro --seeds``): each seed of the run's
    ``seed_table`` trained through the run's schedule, one run folder per phase,
    each phase continuing from the one before; then ``diagnose-base`` over the study's base
    and these, with Stage 1's seed rule, into ``<out>/seeds-<variant>.json``."""
    v, shards = run.variant, work / "shards"
    plan, finals = [], [base_folder(run, work)]
    for seed in run.seed_table:
        last_phase = committed_seed_state(profile, v, seed, run.schedule[-1])
        if (last_phase / "base.ckpt").is_file():  # trained in an earlier sitting
            finals.append(last_phase)
            continue
        before = None  # the previous phase's last state
        for epochs in run.schedule:
            folder = work / "checkpoints" / f"seed-{v}-s{seed}-e{epochs}"
            own = committed_seed_state(profile, v, seed, epochs) / "checkpoints" / "last.ckpt"
            plan.append(Stage(f"seed-{v}-s{seed}-e{epochs}", "train-base", base_spec(
                profile, run, shards, folder, seed, epochs,
                own if own.is_file() else before, run.seed_table_epoch_seeds),
                folder / "base.ckpt",
                keep=own.parent.parent.relative_to(REPO_ROOT),
                keep_base=epochs == run.schedule[-1]))
            before = folder / "checkpoints" / "last.ckpt"
        finals.append(folder)
    plan.append(Stage(f"seeds-{v}", "diagnose-base", DiagnoseSpec(
        shards, variant=v, runs=tuple(finals), split=SELECT_SPLIT,
        out=out / f"seeds-{v}.json"), out / f"seeds-{v}.json"))
    return plan


def stages(profile: Profile, work: Path, out: Path, variants: list[str],
           retrain: bool = False) -> list[Stage]:
    """Every stage of the study in order, for the runs whose variant is in ``variants``;
    a shipped base is used as it is unless ``retrain``."""
    root, shards, cache = work / profile.world_folder, work / "shards", work / "cache"
    plan = [
        # The pilot rule may enlarge val by an amendment: the world then grows (--grow) with
        # the same seed, so its sequences so far are kept as they are.
        Stage("synth", "synth", SynthSpec(root, profile.world_seed, profile.train, profile.val,
                                          0, format=profile.format, world=profile.world,
                                          grow=profile.pilot_rule),
              root / "synth.json"),
        # A calibrated world's likeness to the real scenes, where they are on this machine.
        *([] if profile.world.is_default or not AV2_FIXTURES.is_dir() else [Stage(
            "likeness", "synth-report", SynthReportSpec(
                root, AV2_FIXTURES, work / "likeness" / "gallery.png",
                json=out / "likeness.json"), out / "likeness.json")]),
        Stage("shards", "shards", ShardSpec(root, shards, select_fraction=profile.select_fraction,
                                            format=profile.format),
              shards / SCORED_SPLIT / "manifest.json"),
    ]
    for run in (r for r in profile.runs if r.variant in variants):
        v = run.variant
        base = base_folder(run, work, retrain) / "base.ckpt"
        if run.shipped is None or retrain:
            plan.append(Stage(f"train-base-{v}", "train-base", base_spec(
                profile, run, shards, base.parent, profile.base_seed, run.base_epochs,
                committed_state(run)), base,
                keep=Path(run.resume_from).parent.parent if run.resume_from else None))
        lagged = (f"{v}-lag1",) if profile.consistency else ()
        caches = []
        for name, split in [*((v, s) for s in ("train", SELECT_SPLIT, SCORED_SPLIT)),
                            *((lag, SCORED_SPLIT) for lag in lagged)]:
            limit = run.train_cache_limit if split == "train" else None
            agents = {SELECT_SPLIT: profile.select_agents,
                      SCORED_SPLIT: profile.val_agents}.get(split)
            caches.append(Stage(f"cache-{name}-{split}", "cache-queries", CacheSpec(
                name, split, base, shards, cache, agents=agents, device=profile.cache_device,
                limit=limit),
                cache / name / f"{split}.zarr"))
        if profile.arms:
            # The scored split's cache waits until its evaluation: decoders come first, as
            # they are what a sitting commits.
            scored = [c for c in caches if c.spec.split == SCORED_SPLIT]
            arm_plan = arm_stages(profile, run, base, cache, shards, work, out, scored, root)
            # Only the decoders and the choice read train's and select's caches: a machine
            # that holds them all committed builds val's cache alone.
            choosing = [s for s in arm_plan if s not in scored and s.name != f"eval-{v}"]
            if not all(s.committed for s in choosing):
                plan += [c for c in caches if c not in scored]
            plan += arm_plan
            continue
        decoders = [(f"train-agg-{v}-{suffix}", agg,
                     work / "checkpoints" / f"agg-{v}-{suffix}" / "agg.ckpt", extra)
                    for suffix, agg, extra in decoder_runs(run)]
        training = [Stage(name, "train-agg", TrainAggSpec(
            cache, variant=v, agg=agg, base_ckpt=base, out=ckpt.parent,
            seed=profile.agg_seed, epochs=profile.agg_epochs, select_split=SELECT_SPLIT,
            accelerator=profile.accelerator, devices="1", **extra), ckpt, single_process=True)
            for name, agg, ckpt, extra in decoders]
        control = tuple(ckpt for _, _, ckpt, extra in decoders if extra.get("input") == "latest")
        if profile.decisive_check and control:
            # The check needs only train's and select's caches and the control: it runs
            # before the rest, so a base that fails it costs the least.
            first = [c for c in caches if c.spec.split in ("train", SELECT_SPLIT)]
            controls = [t for t in training if t.output in control]
            plan += [*first, *controls, eval_val_stage(
                profile, f"check-{v}-{SELECT_SPLIT}", f"{v}-{SELECT_SPLIT}", base, cache,
                shards, root, out, v, SELECT_SPLIT, control)]
            caches = [c for c in caches if c not in first]
            training = [t for t in training if t not in controls]
        plan += [*caches, *training]
        plan.append(eval_val_stage(
            profile, f"eval-{v}", f"{v}-{SCORED_SPLIT}", base, cache, shards, root, out, v,
            SCORED_SPLIT, tuple(ckpt for _, _, ckpt, _ in decoders),
            previous_cache=cache if lagged else None))
    return plan


def side_by_side(plan: list[Stage]) -> list[list[Stage]]:
    """The plan cut into groups: each run of consecutive single-process stages is one group
    (run concurrently), every other stage a group of its own."""
    groups: list[list[Stage]] = []
    for stage in plan:
        if stage.single_process and groups and groups[-1][-1].single_process:
            groups[-1].append(stage)
        else:
            groups.append([stage])
    return groups


def elapsed(record: dict[str, dict]) -> float:
    """Wall seconds the recorded stages took, stages that ran side by side counted once
    (a stage recorded without its start time counts whole)."""
    spans = sorted((r["started"], r["started"] + r["wall_s"]) for r in record.values()
                   if "started" in r)
    total = sum(r["wall_s"] for r in record.values() if "started" not in r)
    end = float("-inf")
    for lo, hi in spans:
        total += max(0.0, hi - max(lo, end))
        end = max(end, hi)
    return total


def save_state(stage: Stage) -> str:
    """Copy a base training's ``last.ckpt`` and CSV logs to ``REPO_ROOT / stage.keep``
    unless the state there is as far on, and a trained ``keep_base`` stage's ``base.ckpt``
    and ``metrics.json``; -> what was done, in a line. A finished phase is kept too: on a
    bare machine the next phase of its schedule continues from it."""
    last = stage.spec.out / "checkpoints" / "last.ckpt"
    keep = REPO_ROOT / stage.keep
    if not last.is_file():
        return f"{stage.name}: no epoch trained yet"
    kept = keep / "checkpoints" / "last.ckpt"
    kept.parent.mkdir(parents=True, exist_ok=True)
    copy = kept.with_name(".last.ckpt.copy")
    try:
        # The copy is what gets read and kept: the run may be rewriting last.ckpt meanwhile.
        shutil.copyfile(last, copy)
        epoch = trained_epochs(copy, name=last)
        if kept.is_file() and (held := trained_epochs(kept)) >= epoch:
            said = f"{stage.name}: {stage.keep} already holds epoch {held - 1}'s state"
        else:
            copy_logs(stage.spec.out, keep)
            os.replace(copy, kept)
            said = f"{stage.name}: epoch {epoch - 1}'s state -> {stage.keep} (commit it)"
    finally:
        copy.unlink(missing_ok=True)
    trained = [stage.spec.out / name for name in ("base.ckpt", "metrics.json")]
    if stage.keep_base and all(path.is_file() for path in trained):
        kept_as = [keep / path.name for path in trained]
        if not all(k.is_file() and filecmp.cmp(p, k, shallow=False)
                   for p, k in zip(trained, kept_as, strict=True)):
            copy_logs(stage.spec.out, keep)  # the last epoch's row may have come after
            for path, target in zip(trained, kept_as, strict=True):
                atomic_copy(path, target)
            said += f"; trained: its base.ckpt and metrics.json -> {stage.keep} (commit them)"
    return said


def copy_logs(run: Path, keep: Path) -> None:
    """A run folder's CSV logs (``logs/version_*/*``) into ``keep``, each file atomically."""
    for source in sorted(run.glob("logs/version_*/*")):
        target = keep / source.relative_to(run)
        target.parent.mkdir(parents=True, exist_ok=True)
        atomic_copy(source, target)


def trained_epochs(checkpoint: Path, name: Path | None = None) -> int:
    """How many epochs a Lightning ``last.ckpt`` has finished (``name``: the file it is a
    copy of, for the error)."""
    try:
        state = read_checkpoint(checkpoint, trusted=True)  # Lightning's state holds more
    except CheckpointError as err:
        raise InputError(f"{name or checkpoint}: not a readable checkpoint (caught while "
                         f"written? run again): {err}") from err
    return int(state["epoch"]) + 1


def read_record(work: Path) -> dict:
    path = work / "stages.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def write_record(work: Path, record: dict) -> None:
    atomic_write(work / "stages.json",
                 lambda tmp: tmp.write_text(json.dumps(record, indent=1, sort_keys=True)))


def run_stage(stage: Stage, log: Path) -> dict:
    """Run one stage's command, its output teed to ``log``; -> its record (start time as
    seconds since the epoch, wall seconds)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    log.parent.mkdir(parents=True, exist_ok=True)
    print(f"repro: {stage.name}: tempens {' '.join(stage.argv)}", flush=True)
    started, epoch = time.perf_counter(), time.time()
    with log.open("w", buffering=1) as sink:  # line-buffered: the log follows the run
        child = subprocess.Popen([sys.executable, "-m", "pipeline.cli", *stage.argv], env=env,
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for line in child.stdout:
            sink.write(line)
            sys.stdout.write(line)
            sys.stdout.flush()
        rc = child.wait()
    wall = time.perf_counter() - started
    if rc != 0:
        raise StageError(f"stage {stage.name} exited with {rc} after {wall:.0f} s; see {log}")
    return {"wall_s": wall, "started": epoch, "argv": list(stage.argv),
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def run_plan(profile: Profile, plan: list[Stage], work: Path, jobs: int) -> None:
    """Run the stages not done yet, consecutive single-process ones side by side."""
    for group in side_by_side(plan):
        record = read_record(work)
        todo = []
        for stage in group:
            done = record.get(stage.name)
            if done is not None and stage.output.exists():
                print(f"repro: {stage.name}: done in an earlier run ({done['wall_s']:.0f} s)")
            elif stage.committed and stage.output.exists():
                print(f"repro: {stage.name}: kept from an earlier sitting ({stage.output})")
            else:
                todo.append(stage)
        with ThreadPoolExecutor(max(1, min(jobs, len(todo) or 1))) as pool:
            done_now = pool.map(lambda s: run_stage(s, work / "logs" / f"{s.name}.log"), todo)
            for stage, entry in zip(todo, done_now, strict=True):  # in order; raises the first
                if stage.keep_decoder:
                    kept = keep_decoder(profile, stage.spec.variant, stage.spec.out)
                    print(f"repro: kept {kept}")
                # Re-read: a run of another variant may have recorded stages meanwhile.
                write_record(work, {**read_record(work), stage.name: entry})


def run(args: argparse.Namespace) -> int:
    profile = PROFILES[args.profile]
    work = args.work or data_path("repro") / profile.name
    out = args.out or Path("reports") / ("repro" if profile.name == "cpu"
                                         else f"repro-{profile.name}")
    known = [r.variant for r in profile.runs]
    variants = args.variants or known
    unknown = sorted(set(variants) - set(known))
    if unknown:
        raise InputError(f"--variants {unknown}: the {profile.name} profile runs {known}")
    runs = [r for r in profile.runs if r.variant in variants]
    if not args.retrain_base:
        check_shipped(runs)  # before any stage runs
    plan = stages(profile, work, out, variants, args.retrain_base)
    if args.seeds:
        tabled = [r for r in runs if r.seed_table]
        if not tabled:
            raise InputError(f"--seeds: no run of the {profile.name} profile in "
                             f"{', '.join(variants)} has a seed table")
        plan = plan[:2] + [s for r in tabled for s in seed_stages(profile, work, out, r)]
    if args.until is not None and args.until not in [s.name for s in plan]:
        raise InputError(f"--until {args.until}: no such stage ({', '.join(s.name for s in plan)})")
    if args.save_state:
        kept = [s for s in plan if s.keep is not None]
        for stage in kept:
            print(f"repro: {save_state(stage)}")
        print(f"repro: --save-state: {len(kept)} base trainings looked at")
        return 0
    if args.list:
        for stage in plan:
            print(f"{stage.name}: tempens {' '.join(stage.argv)}")
        return 0
    started = time.perf_counter()
    while True:
        last = len(plan) if args.until is None else [s.name for s in plan].index(args.until) + 1
        run_plan(profile, plan[:last], work, args.jobs)
        if args.until is not None or args.seeds:
            break
        # A stage may have made a choice that plans more (study v3's frame-dropout arm).
        replanned = stages(profile, work, out, variants, args.retrain_base)
        if [s.name for s in replanned] == [s.name for s in plan]:
            break
        plan = replanned
    if args.until is not None:
        print(f"repro: stopped after {args.until} ({time.perf_counter() - started:.0f} s)")
        return 0
    from pipeline.repro.report import reported_stages, write_study

    record = read_record(work)

    # The summary covers every variant already run, in the full plan's order. A variant run
    # in an earlier sitting, on a machine whose work folder is gone, keeps the stage times its
    # summary reported; stages run here replace theirs, and stages no longer planned drop.
    everything = stages(profile, work, out, known, args.retrain_base)
    times = {**reported_stages(out), **record}
    bases = {r.variant: base_folder(r, work, args.retrain_base) for r in profile.runs}
    summary = {s.name: times[s.name] for s in everything if s.name in times}
    if profile.arms:
        for run in profile.runs:
            write_curves(out, run.variant, bases[run.variant] / "metrics.json", {
                s.spec.out.name: s.spec.out for s in everything
                if s.command == "train-agg" and s.spec.variant == run.variant})
        md = write_arms_study(profile, out, summary)
    else:
        md = write_study(profile, work, out, list(profile.runs), bases, summary)
    print(f"repro: {profile.name}: {len(plan)} stages, {elapsed(summary) / 60:.1f} min of wall "
          f"time in all ({time.perf_counter() - started:.0f} s in this run) -> {md}")
    return 0

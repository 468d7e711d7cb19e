"""Study v3's stages (``docs/repro-v3.md``): each injection point's TempEns decoders and
latest-only controls, one pair per seed; the choice on ``select`` of the injection point the
frame-dropout arm trains on; that arm; and ``eval-study`` on val. Study AV1's
(``docs/repro-av1.md``) are the same with aggregations for arms, one shared control per seed,
the decisive check after the first control, the pilot rule on ``select`` before val is
touched, no dropout arm, and ``eval-val`` of the first seed's decoders beside
``eval-study``. Study v4's (``docs/repro-v4.md``) are v3's with one injection point and no
dropout arm, and AV1's check, pilot and ``eval-val`` rows.

A trained decoder is kept under ``data/weights/<profile>-agg-<variant>/<run folder>/`` (its
``agg.ckpt``, weights and record only, and ``metrics.json``), to commit: a bare machine uses
a kept decoder instead of training it again, so the study resumes across sittings.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from model.checkpoint import sha256_file
from model.errors import InputError
from pipeline.aggregation.command import TrainAggSpec
from pipeline.evaluate.command import EvalSpec
from pipeline.files import atomic_copy, atomic_write
from pipeline.repro.profiles import REPO_ROOT, Profile, VariantRun
from pipeline.repro.stage import Stage
from pipeline.shards.layout import SELECT_SPLIT
from pipeline.study.command import StudySpec


def kept_folder(profile: Profile, variant: str) -> Path:
    """Where a profile's trained decoders of one variant are committed."""
    return REPO_ROOT / "data" / "weights" / f"{profile.name}-agg-{variant}"


def decoder_name(inject: str, seed: int, control: bool, dropout: bool = False) -> str:
    """A decoder's folder: ``<inject>[-dropout|-latest]-s<seed>``."""
    return f"{inject}{'-latest' if control else ''}{'-dropout' if dropout else ''}-s{seed}"


def choice(path: Path) -> str | None:
    """The injection point chosen on ``select`` (``eval-study``'s JSON), None before."""
    return json.loads(path.read_text())["choice"] if path.is_file() else None


#: The pilot rule's margin over the sequences a 1% MDE needs (docs/repro-av1.md).
PILOT_MARGIN = 1.15


def eval_val_stage(profile: Profile, name: str, report: str, base: Path, cache: Path,
                   shards: Path, root: Path, out: Path, variant: str, split: str,
                   decoders: tuple[Path, ...], **extra) -> Stage:
    """An ``eval-val`` stage of ``decoders`` on ``split``, its report ``<out>/<report>.*``."""
    return Stage(name, "eval-val", EvalSpec(
        base, cache, shards, variant=variant, split=split, agg_ckpts=decoders, name=report,
        av2_root=root, out=out, n_resamples=profile.n_resamples, device=profile.cache_device,
        **extra), out / f"{report}.json")


def pilot_size(select_json: Path, arm: str) -> int:
    """Scenarios val needs for an 80%-power MDE of ``arm``'s (b) at 1% of ``single_frame``'s
    minFDE6, from ``select``'s eval-study, with the pilot's margin. One agent a scenario
    (AV1): (2.80 SD / target)^2; several: that many agents times the clustering's design
    effect (at least 1), over the agents a scenario holds."""
    scored = json.loads(select_json.read_text())["scored"]
    b = scored["arms"][arm]["b"]
    per_scenario = scored["agents"] / scored["scenarios"]
    design = 1.0 if per_scenario == 1 else max(1.0, b["design_effect"])
    needed = (2.80 * b["agent_sd"] / scored["mde_target"]) ** 2 * design / per_scenario
    return math.ceil(needed * PILOT_MARGIN)


def keep_decoder(profile: Profile, variant: str, run_folder: Path) -> str:
    """Copy a trained decoder's ``agg.ckpt`` and ``metrics.json`` to its kept folder and
    list its sha256 in ``SHA256SUMS``; -> what was done, in a line."""
    folder = kept_folder(profile, variant)
    target = folder / run_folder.name
    target.mkdir(parents=True, exist_ok=True)
    for name in ("agg.ckpt", "metrics.json"):
        atomic_copy(run_folder / name, target / name)
    sums = sorted(f"{sha256_file(p)}  {p.relative_to(folder)}"
                  for p in folder.glob("*/agg.ckpt"))
    atomic_write(folder / "SHA256SUMS", lambda tmp: tmp.write_text("\n".join(sums) + "\n"))
    return f"{run_folder.name} -> {target.relative_to(REPO_ROOT)} (commit it)"


def arm_stages(profile: Profile, run: VariantRun, base: Path, cache: Path, shards: Path,
               work: Path, out: Path, val_caches: list[Stage], root: Path) -> list[Stage]:
    """The decoders, the choice, the dropout arm (once the choice is made), ``val_caches``
    and the val evaluation of one variant; a kept decoder is used, not retrained."""
    v = run.variant
    by_agg = profile.arm_axis == "agg"

    def trainer(arm: str, seed: int, control: bool, dropout: bool = False) -> Stage:
        name = decoder_name(arm, seed, control, dropout)
        folder = work / "checkpoints" / f"agg-{v}-{name}"
        kept = kept_folder(profile, v) / folder.name / "agg.ckpt"  # as keep_decoder names it
        spec = TrainAggSpec(
            cache, variant=v, agg=arm if by_agg else profile.arm_agg, base_ckpt=base,
            out=folder, seed=seed, epochs=profile.agg_epochs, select_split=SELECT_SPLIT,
            select_agents="cached", inject="refine" if by_agg else arm,
            input="latest" if control else "temporal",
            frame_dropout=profile.frame_dropout if dropout else 0.0,
            accelerator=profile.accelerator, devices="1")
        return Stage(f"train-agg-{v}-{name}", "train-agg", spec,
                     kept if kept.is_file() else folder / "agg.ckpt", single_process=True,
                     keep_decoder=not kept.is_file(), committed=kept.is_file())

    if by_agg:  # each seed's shared control first: the decisive check reads the first
        plan = [trainer(arm, seed, arm == profile.arm_agg and control)
                for seed in profile.agg_seeds
                for arm, control in [(profile.arm_agg, True), *((a, False) for a in profile.arms)]]
    else:
        plan = [trainer(inject, seed, control) for inject in profile.arms
                for seed in profile.agg_seeds for control in (False, True)]
    if profile.decisive_check:  # right after the first control: a base that fails costs least
        first = next(i for i, s in enumerate(plan) if s.spec.input == "latest")
        plan.insert(first + 1, eval_val_stage(
            profile, f"check-{v}-{SELECT_SPLIT}", f"{v}-{SELECT_SPLIT}-check", base, cache,
            shards, root, out, v, SELECT_SPLIT, (plan[first].output,)))
    chosen_json = out / f"{v}-{SELECT_SPLIT}.json"
    trained = tuple(s.output for s in plan if s.command == "train-agg")
    plan.append(Stage(f"choose-{v}", "eval-study", StudySpec(
        base, trained, cache, shards, variant=v, split=SELECT_SPLIT,
        frames=profile.study_frames, name=f"{v}-{SELECT_SPLIT}", out=out,
        study=profile.study, n_resamples=profile.n_resamples), chosen_json,
        committed=chosen_json.is_file() and all(s.committed for s in plan
                                                 if s.command == "train-agg")))
    chosen = choice(chosen_json)
    if chosen is None:
        return plan  # the dropout arm and the evaluation are planned once the choice is made
    if profile.pilot_rule and (needed := pilot_size(chosen_json, profile.arms[0])) > profile.val:
        raise InputError(
            f"{chosen_json}: the pilot rule ({profile.protocol}) needs {needed} val sequences "
            f"for a 1% MDE of {profile.arms[0]}'s (b), and the {profile.name} profile has "
            f"{profile.val}: write the amendment, set its val to {needed}, and run again "
            f"(synth grows the world)")
    if profile.frame_dropout > 0:
        plan += [trainer(chosen, seed, False, dropout=True) for seed in profile.agg_seeds]
    decoders = tuple(s.output for s in plan if s.command == "train-agg")
    plan += val_caches
    plan.append(Stage(f"eval-{v}", "eval-study", StudySpec(
        base, decoders, cache, shards, variant=v, split="val", frames=profile.study_frames,
        name=f"{v}-val", out=out, agents_out=work / f"{v}-val-agents.npz",
        world=None if profile.world.is_default else root, study=profile.study,
        n_resamples=profile.n_resamples), out / f"{v}-val.json"))
    if profile.mechanism_rows:  # the first seed's decoders through eval-val: v2's rows
        first = [s.output for s in plan if s.command == "train-agg"
                 and s.spec.seed == profile.agg_seeds[0]]
        plan.append(eval_val_stage(profile, f"eval-{v}-rows", f"{v}-val-rows", base, cache,
                                   shards, root, out, v, "val", tuple(first),
                                   previous_cache=cache if profile.consistency else None))
    return plan


def write_arms_study(profile: Profile, out: Path, times: dict[str, dict]) -> Path:
    """``<out>/<summary>``: each variant's val and ``select`` reports as eval-study wrote
    them, and the stage times; -> its path."""
    from pipeline.repro.command import elapsed

    lines = [f"# {profile.title}", "",
             f"Protocol: [{profile.protocol}](../../{profile.protocol}). Generated by "
             f"`tempens repro --profile {profile.name}`; every figure is eval-study's.", ""]
    for run in profile.runs:
        for part in ("val", SELECT_SPLIT, "curves"):
            report = out / f"{run.variant}-{part}.md"
            if report.is_file():
                lines += [report.read_text(), ""]
    lines += ["## Stages", "", "| stage | wall, min |", "|---|---|"]
    lines += [f"| {name} | {entry['wall_s'] / 60:.1f} |" for name, entry in times.items()]
    lines += ["", f"{elapsed(times) / 60:.1f} min of wall time in all (side-by-side stages "
                  "counted once).", ""]
    path = out / profile.summary
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda tmp: tmp.write_text("\n".join(lines)))
    return path

"""``tempens repro`` end to end on the tiny profile: every stage, the report, the resume."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from model.errors import InputError
from pipeline.cli import main
from pipeline.repro.command import stages
from pipeline.repro.profiles import CPU, PROFILES, TINY
from pipeline.repro.report import run_markdown, seed_markdown


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    base = tmp_path_factory.mktemp("repro")
    work, out = base / "work", base / "reports"
    assert main(["repro", "--profile", "tiny", "--work", str(work), "--out", str(out)]) == 0
    return work, out


def test_the_study_runs_every_stage_and_reports(study):
    work, out = study
    record = json.loads((work / "stages.json").read_text())
    assert list(record) == sorted(s.name for s in stages(TINY, work, out, ["50_60"]))
    assert all(r["wall_s"] > 0 for r in record.values())
    summary = json.loads((out / "study.json").read_text())
    run = summary["runs"][0]
    assert run["variant"] == "50_60" and run["num_scored"] == TINY.val
    # Checkpoints chosen on the carved split, the report scored on val, each named by its
    # shards and the world's seed.
    def split(name: str) -> dict:
        manifest = json.loads((work / "shards" / name / "manifest.json").read_text())
        return {"split": name, "shard_fingerprint": manifest["fingerprint"],
                "world_seed": TINY.world_seed}
    assert run["selection"] == {"scored": split("val"), "base": split("select"),
                                "decoders": {"learned_add": split("select"),
                                             "learned_cross_attn_zero_init": split("select"),
                                             "learned_cross_attn": split("select"),
                                             "latest_only_learned_add": split("select")}}
    assert run["primary"]["decision"]
    assert set(run["secondary"]) == {"minADE6", "MR6", "brier_minFDE6", "minFDE1"}
    assert set(run["cross_attn_open"]) == {"learned_cross_attn", "learned_cross_attn_zero_init"}
    diagnostics = run["diagnostics"]
    assert len(diagnostics["per_frame"]) == 10 and diagnostics["oracle"]["pool"] == 60
    assert diagnostics["oracle"]["minFDE60"] <= diagnostics["latest_frame"]["minFDE6"]
    md = (out / "README.md").read_text()
    for text in ("**Primary endpoint**", "Headroom and diagnostics", "Wall time per stage",
                 "train-base-50_60", "50_60-val.md"):
        assert text in md
    shards = json.loads((work / "shards" / "select" / "manifest.json").read_text())
    assert shards["num_scenarios"] == round(TINY.select_fraction * TINY.train)


def test_a_second_run_only_rebuilds_the_report(study, capsys):
    work, out = study
    before = (work / "stages.json").read_text()
    assert main(["repro", "--profile", "tiny", "--work", str(work), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert printed.count("done in an earlier run") == len(stages(TINY, work, out, ["50_60"]))
    assert (work / "stages.json").read_text() == before


def test_the_base_line_names_the_variants_own_horizon(study):
    work, out = study
    run = json.loads((out / "study.json").read_text())["runs"][0]
    md = "\n".join(run_markdown(run, out))
    assert "(all 60 predicted steps)" in md
    # The base's selection split by its world and shards, not a dict's repr.
    assert f"min; on `select` (world seed {TINY.world_seed}, shards `" in md
    assert "(all 70 predicted steps)" in "\n".join(run_markdown({**run, "variant": "40_70"}, out))


def test_the_seed_table_gives_each_seeds_base_and_the_rules_verdict(tmp_path):
    """One row per seed's base (minFDE6, MR6, the collapse figures) and the rule's outcome."""
    figures = {"minFDE": 1.757, "MR": 0.357, "minFDE1": 6.908, "fde6_over_fde1": 0.254,
               "effective_modes": 5.71, "collapsed": False}
    runs = ["w/base-50_60", "w/seed-50_60-s2024-e32"]
    path = tmp_path / "seeds-50_60.json"
    path.write_text(json.dumps({
        "variant": "50_60", "split": "select", "runs": runs,
        "bases": {str(Path(r) / "base.ckpt"): {**figures, "collapsed": i == 1}
                  for i, r in enumerate(runs)},
        "seeds": {"minFDE6_spread": 0.0, "flagged": 1, "robust": False}}))
    md = "\n".join(seed_markdown(path))
    assert "| `base-50_60` | 1.757 | 0.357 | 6.908 | 0.25 | 5.71 | no |" in md
    assert "| `seed-50_60-s2024-e32` | 1.757 | 0.357 | 6.908 | 0.25 | 5.71 | yes |" in md
    assert "spread 0.0% (rule: at most 10%), 1 flagged: the recipe is **not** robust." in md
    assert seed_markdown(tmp_path / "absent.json") == []


def test_v2_reports_both_co_primary_endpoints_beside_a_written_readme(study, tmp_path):
    """Protocol v2: learned_add minus its latest-only control is endpoint (b), and the
    generated summary goes to study.md, leaving the study's written README alone."""
    import dataclasses
    import shutil

    from pipeline.repro.command import base_folder
    from pipeline.repro.report import write_study
    work, out = study
    copy = tmp_path / "reports"
    shutil.copytree(out, copy)
    (copy / "README.md").write_text("written by hand\n")
    profile = dataclasses.replace(TINY, co_primary_control=True, summary="study.md")
    record = json.loads((work / "stages.json").read_text())
    md = write_study(profile, work, copy, list(profile.runs),
                     {r.variant: base_folder(r, work) for r in profile.runs}, record)
    assert md == copy / "study.md" and (copy / "README.md").read_text() == "written by hand\n"
    text = md.read_text()
    assert "**Co-primary endpoint (a)**" in text and "**Co-primary endpoint (b)**" in text
    run = json.loads((copy / "study.json").read_text())["runs"][0]
    contrast = json.loads((out / "50_60-val.json").read_text())["contrasts"]["learned_add"]
    assert run["co_primary_control"]["difference"] == contrast["minFDE6"]["difference"]
    assert run["co_primary_control"]["control"] == "latest_only_learned_add"
    # Reported once, as (b), not again among the exploratory contrasts.
    assert "minus `latest_only_learned_add` (the same recipe fed" not in text
    # v1's summary keeps its primary endpoint alone.
    assert "**Primary endpoint**" in (out / "README.md").read_text()


def test_the_summary_keeps_stage_times_reported_by_an_earlier_sitting(
        tmp_path, monkeypatch, capsys):
    """A variant run elsewhere (its work folder gone) keeps its stage times in the summary;
    a stage run again here reports this run's time; a stage the plan no longer has drops.
    The closing line's total is the summary's."""
    from pipeline.repro import command, report

    def fake_stage(stage, log):
        stage.output.parent.mkdir(parents=True, exist_ok=True)
        stage.output.write_text("{}")
        return {"wall_s": 60.0}
    monkeypatch.setattr(command, "run_stage", fake_stage)
    monkeypatch.setattr(report, "summarise_run", lambda *args, **kwargs: None)
    out = tmp_path / "reports"
    out.mkdir()
    earlier = {"synth": {"wall_s": 1e6}, "eval-50_60": {"wall_s": 4321.0},
               "train-base-50_60": {"wall_s": 99.0}}  # before 50_60's base was shipped
    (out / "study.json").write_text(json.dumps({"stages": earlier}))
    assert main(["repro", "--profile", "v2", "--variants", "40_70", "--work",
                 str(tmp_path / "work"), "--out", str(out)]) == 0
    reported = json.loads((out / "study.json").read_text())["stages"]
    assert reported["eval-50_60"] == {"wall_s": 4321.0}
    assert reported["synth"] == {"wall_s": 60.0} == reported["eval-40_70"]
    assert "train-base-50_60" not in reported
    md = (out / PROFILES["v2"].summary).read_text()
    assert "| eval-50_60 | 72.0 |" in md and "train-base-50_60" not in md
    total = re.search(r"\| total \(stages run side by side counted once\) \| ([\d.]+) \|", md)
    assert f"{total[1]} min of wall time in all" in capsys.readouterr().out


def test_a_stage_recorded_by_another_run_meanwhile_is_kept(tmp_path, monkeypatch):
    """Two variants' runs may share a work folder: each records its stages without
    dropping what the other recorded since it started."""
    from pipeline.repro import command

    def fake_stage(stage, log):
        stage.output.parent.mkdir(parents=True, exist_ok=True)
        stage.output.write_text("{}")
        if stage.name == "synth":  # the other run finishes a stage while this one works
            command.write_record(tmp_path, {**command.read_record(tmp_path),
                                            "train-base-40_70": {"wall_s": 1.0}})
        return {"wall_s": 2.0}
    monkeypatch.setattr(command, "run_stage", fake_stage)
    assert main(["repro", "--profile", "tiny", "--work", str(tmp_path), "--out",
                 str(tmp_path / "out"), "--until", "shards"]) == 0
    assert set(command.read_record(tmp_path)) == {"synth", "shards", "train-base-40_70"}


def test_the_seed_table_trains_each_seed_through_the_schedule_and_resumes_bare(
        study, tmp_path, monkeypatch):
    """``repro --seeds``: each seed through the base's two-phase schedule (the second phase
    continues the first's last state), then the seed rule over the study's base and them.
    On a bare machine a phase continues from its committed state; a phase whose committed
    state is complete leaves it in its run folder for the next phase."""
    import dataclasses
    import shutil

    from pipeline.repro import command
    work = tmp_path / "work"
    shutil.copytree(study[0], work)
    run = dataclasses.replace(TINY.runs[0], base_schedule=(1, 2), seed_table=(7,))
    monkeypatch.setitem(PROFILES, "tiny", dataclasses.replace(TINY, runs=(run,)))
    monkeypatch.setattr(command, "REPO_ROOT", tmp_path / "repo")  # "committed" states
    argv = ["repro", "--profile", "tiny", "--work", str(work), "--out", str(tmp_path / "out"),
            "--seeds"]
    assert main(argv) == 0
    record = command.read_record(work)
    assert {"seed-50_60-s7-e1", "seed-50_60-s7-e2", "seeds-50_60"} <= set(record)
    longer = work / "checkpoints" / "seed-50_60-s7-e2"
    assert len(json.loads((longer / "metrics.json").read_text())["per_epoch"]) == 2
    table = json.loads((tmp_path / "out" / "seeds-50_60.json").read_text())
    assert [Path(r).name for r in table["runs"]] == ["base-50_60", "seed-50_60-s7-e2"]
    assert set(table["seeds"]) == {"minFDE6_spread", "flagged", "robust"}
    assert "## Seed table of the base recipe (50_60)" in (tmp_path / "out" / "README.md"
                                                          ).read_text()
    # A bare machine: the first phase's state committed (data/weights/README.md: its
    # last.ckpt and logs), the run folders gone.
    first = work / "checkpoints" / "seed-50_60-s7-e1"
    committed = command.committed_seed_state(PROFILES["tiny"], "50_60", 7, 1)
    for part in ("checkpoints", "logs"):
        shutil.copytree(first / part, committed / part)
    shutil.rmtree(first)
    shutil.rmtree(longer)
    command.write_record(work, {k: v for k, v in record.items() if not k.startswith("seed")})
    assert main(argv) == 0
    assert (first / "checkpoints" / "last.ckpt").is_file() and (longer / "base.ckpt").is_file()
    assert len(json.loads((longer / "metrics.json").read_text())["per_epoch"]) == 2
    # --save-state commits each phase where a bare machine looks for it.
    assert main([*argv, "--save-state"]) == 0
    second = command.committed_seed_state(PROFILES["tiny"], "50_60", 7, 2)
    assert ((second / "checkpoints" / "last.ckpt").read_bytes()
            == (longer / "checkpoints" / "last.ckpt").read_bytes())
    # The phase the table reads is committed with its chosen base; the first phase is not.
    for name in ("base.ckpt", "metrics.json"):
        assert (second / name).read_bytes() == (longer / name).read_bytes()
    assert not (committed / "base.ckpt").exists()
    # The next bare machine trains nothing of that seed and reads the committed base.
    shutil.rmtree(first)
    shutil.rmtree(longer)
    command.write_record(work, {k: v for k, v in record.items() if not k.startswith("seed")})
    assert main(argv) == 0
    assert not first.exists() and not longer.exists()
    table = json.loads((tmp_path / "out" / "seeds-50_60.json").read_text())
    assert sorted(Path(r).name for r in table["runs"]) == ["base-50_60", second.name]
    assert str(second) in table["runs"]


def test_list_and_bad_options(tmp_path, capsys):
    assert main(["repro", "--profile", "cpu", "--work", str(tmp_path), "--list"]) == 0
    listed = capsys.readouterr().out
    assert "--select-fraction 0.1" in listed and "train-agg-40_70-add" in listed
    assert not (tmp_path / "stages.json").exists()
    with pytest.raises(InputError, match="--variants"):
        main(["repro", "--profile", "tiny", "--work", str(tmp_path), "--variants", "40_70"])
    with pytest.raises(InputError, match="no such stage"):
        main(["repro", "--profile", "tiny", "--work", str(tmp_path), "--until", "nope"])


def test_profiles_follow_the_protocol():
    assert set(PROFILES) == {"cpu", "gpu", "v2", "v3", "demo", "tiny", "tiny-arms", "av1",
                             "tiny-av1", "v4", "tiny-v4"}
    assert CPU.val >= 1000 and round(CPU.train * (1 - CPU.select_fraction)) >= 2000
    main_run = CPU.runs[0]
    assert main_run.variant == "50_60" and main_run.train_cache_limit is None
    assert set(main_run.aggs) == {"add", "mean", "cross_attn"} and CPU.agg_epochs == 8


def test_decoder_stages_are_grouped_to_run_side_by_side(tmp_path):
    from pipeline.repro.command import side_by_side
    plan = stages(CPU, tmp_path, tmp_path / "out", ["50_60"])
    groups = [[s.name for s in g] for g in side_by_side(plan)]
    assert ["train-agg-50_60-add", "train-agg-50_60-mean", "train-agg-50_60-cross_attn",
            "train-agg-50_60-cross_attn-standard", "train-agg-50_60-latest-add"] in groups
    assert all(len(g) == 1 for g in groups if not g[0].startswith("train-agg"))


def test_elapsed_counts_side_by_side_stages_once():
    from pipeline.repro.command import elapsed
    record = {"synth": {"wall_s": 10.0},  # recorded without a start: counted whole
              "a": {"started": 100.0, "wall_s": 50.0}, "b": {"started": 120.0, "wall_s": 50.0},
              "c": {"started": 200.0, "wall_s": 5.0}}
    assert elapsed(record) == 10.0 + 70.0 + 5.0


def test_the_gpu_profile_runs_every_stage_on_the_gpu(tmp_path):
    from pipeline.repro.profiles import GPU
    plan = stages(GPU, tmp_path, tmp_path / "out", ["50_60", "40_70"])
    by_name = {s.name: s.argv for s in plan}
    assert "gpu" in by_name["train-base-50_60"] and "gpu" in by_name["train-agg-40_70-add"]
    assert "--device cuda" in " ".join(by_name["cache-40_70-val"])
    assert "--max-train-windows" not in by_name["train-base-50_60"]


def test_a_shipped_base_is_used_only_with_its_hash(tmp_path, monkeypatch, capsys):
    import dataclasses

    from model.checkpoint import sha256_file
    from pipeline.repro.profiles import ShippedBase

    folder = tmp_path / "weights"
    folder.mkdir()
    (folder / "base.ckpt").write_bytes(b"a base")
    digest = sha256_file(folder / "base.ckpt")

    def with_base(sha: str):
        run = dataclasses.replace(TINY.runs[0], shipped=ShippedBase(str(folder), sha))
        monkeypatch.setitem(PROFILES, "tiny", dataclasses.replace(TINY, runs=(run,)))

    argv = ["repro", "--profile", "tiny", "--work", str(tmp_path / "work"), "--list"]
    with_base(digest)
    assert main(argv) == 0
    listed = capsys.readouterr().out
    assert "train-base-50_60" not in listed and f"--base-ckpt {folder}/base.ckpt" in listed
    assert main([*argv, "--retrain-base"]) == 0
    assert "train-base-50_60: tempens train-base" in capsys.readouterr().out

    with_base("0" * 64)  # the file is not the protocol's base: refused before any stage
    with pytest.raises(InputError, match=r"base.ckpt: sha256 \w{12}\.\.\. is not the shipped "):
        main(argv[:-1])
    assert not (tmp_path / "work" / "stages.json").exists()
    (folder / "base.ckpt").unlink()
    with pytest.raises(InputError, match="shipped 50_60 base is missing"):
        main(argv)


def test_the_v2_profile_is_protocol_v2():
    from pipeline.repro.profiles import V2, V3
    # v3 grows v2's own world by design (docs/repro-v3.md); no other profile touches it.
    others = {p.world_seed for p in PROFILES.values() if p not in (V2, V3)}
    assert V2.world_seed == 6113 and V2.world_seed not in others
    assert V2.protocol == "docs/repro-v2.md" and {r.variant for r in V2.runs} == {"50_60", "40_70"}
    plan = {s.name: s for s in stages(V2, Path("w"), Path("o"), ["50_60"], True)}
    base = plan["train-base-50_60"].spec
    assert (base.train_agents, base.warmup, base.clip, base.open_shards, base.epochs,
            base.max_train_windows, base.seed) == ("all", 0.05, 5.0, 8, 32, 2600, 2023)
    assert "--warmup 0.05 --clip 5.0" in " ".join(plan["train-base-50_60"].argv)
    assert "train-agg-50_60-latest-add" in plan and "--seed 6113" in " ".join(plan["synth"].argv)
    # The consistency diagnostic: val cached one frame back, and read by eval-val.
    assert plan["cache-50_60-lag1-val"].spec.variant == "50_60-lag1"
    assert plan["eval-50_60"].spec.previous_cache == Path("w") / "cache"
    # Stage 2's base is committed with the hash the profile names, and used unless retrained.
    from pipeline.repro.command import check_shipped
    shipped = {r.variant: r for r in V2.runs if r.shipped is not None}
    assert set(shipped) == {"50_60", "40_70"}
    check_shipped(list(shipped.values()))
    plain = {s.name: s for s in stages(V2, Path("w"), Path("o"), ["50_60", "40_70"])}
    assert "train-base-50_60" not in plain and "train-base-40_70" not in plain
    # R2's seeds draw their randomness per epoch (Amendment 5); the study's base did not.
    from pipeline.repro.command import seed_stages
    seeds = seed_stages(V2, Path("w"), Path("o"), V2.runs[0])
    assert all("--epoch-seeds" in s.argv for s in seeds if s.command == "train-base")
    assert "--epoch-seeds" not in plan["train-base-50_60"].argv
    for variant, run in shipped.items():
        assert str(run.shipped.path) in " ".join(plain[f"cache-{variant}-train"].argv)


def test_the_demo_runs_from_v2s_shipped_base_and_selects_nothing_on_val():
    """``make demo`` (issue 38): the shipped 50_60 base, checked by its sha256, on a world of
    its own; every checkpoint chosen on ``select``; the trained base only when asked."""
    from pipeline.repro.command import check_shipped
    from pipeline.repro.profiles import DEMO, V2
    (run,) = DEMO.runs
    assert run.shipped == V2.runs[0].shipped and run.variant == "50_60"
    check_shipped([run])
    assert DEMO.world_seed != V2.world_seed  # a world the base never saw
    plan = {s.name: s for s in stages(DEMO, Path("w"), Path("o"), ["50_60"])}
    assert "train-base-50_60" not in plan
    trained = [s.spec for s in plan.values() if s.command == "train-agg"]
    assert {(t.agg, t.input) for t in trained} >= {("add", "temporal"), ("add", "latest")}
    assert {t.select_split for t in trained} == {"select"}
    assert {t.base_ckpt for t in trained} == {run.shipped.path}
    assert plan["cache-50_60-train"].spec.limit is None  # every train scenario
    assert plan["cache-50_60-train"].spec.agents is None  # train's default: every scored agent
    assert plan["cache-50_60-select"].spec.agents == "scored"  # cached; epochs read its focal
    assert plan["cache-50_60-val"].spec.agents is None  # val's default: the focal agent
    assert plan["eval-50_60"].spec.split == "val"
    # From scratch: v2's recipe, its own run folder, chosen on select.
    scratch = {s.name: s for s in stages(DEMO, Path("w"), Path("o"), ["50_60"], True)}
    base = scratch["train-base-50_60"].spec
    assert (base.train_agents, base.warmup, base.clip, base.select_split, base.resume_from) \
        == ("all", 0.05, 5.0, "select", None)
    assert scratch["eval-50_60"].spec.base_ckpt == Path("w/checkpoints/base-50_60/base.ckpt")


@pytest.mark.parametrize("variant", ["50_60", "40_70"])
def test_the_shipped_v2_decoders_are_the_shipped_bases(variant):
    """Each committed decoder matches its SHA256SUMS line and loads only with its variant's
    shipped base's sha256 (the one its cache was built from)."""
    from model.aggregation.card import ProvenanceError
    from model.aggregation.checkpoint import load_aggregation
    from model.checkpoint import sha256_file
    from pipeline.repro.profiles import REPO_ROOT, V2
    folder = REPO_ROOT / "data" / "weights" / f"v2-agg-{variant}-s2023"
    sums = dict(reversed(line.split()) for line in (folder / "SHA256SUMS").read_text()
                .splitlines())
    assert set(sums) == {f"{n}/agg.ckpt" for n in ("add", "mean", "cross_attn-standard",
                                                   "latest-add")}
    (base,) = [r.shipped for r in V2.runs if r.variant == variant]
    for name, digest in sums.items():
        assert sha256_file(folder / name) == digest
        _, card = load_aggregation(folder / name, expect_base_sha=base.sha256)
        assert card.select_split == "select" and card.variant == variant
    with pytest.raises(ProvenanceError, match="base"):
        load_aggregation(folder / "add" / "agg.ckpt", expect_base_sha="0" * 64)


def test_a_committed_checkpoint_resumes_the_base_on_a_bare_machine(tmp_path, monkeypatch):
    import dataclasses

    from pipeline.repro import command
    monkeypatch.setattr(command, "REPO_ROOT", tmp_path / "repo")
    run = dataclasses.replace(TINY.runs[0], resume_from="data/weights/run/last.ckpt")
    profile = dataclasses.replace(TINY, runs=(run,))

    def base_argv(profile) -> str:
        plan = {s.name: s for s in stages(profile, tmp_path, tmp_path / "out", ["50_60"])}
        return " ".join(plan["train-base-50_60"].argv)
    # The study's first sitting: nothing committed yet, so it trains from scratch.
    assert "--resume-from" not in base_argv(profile)
    state = tmp_path / "repo" / "data" / "weights" / "run" / "last.ckpt"
    state.parent.mkdir(parents=True)
    state.write_bytes(b"state")
    # Its own last.ckpt first (--resume), else the committed one.
    assert f"--resume --resume-from {state}" in base_argv(profile)
    assert "--resume-from" not in base_argv(TINY)


def test_the_decisive_check_scores_the_control_on_select(tmp_path):
    import dataclasses

    from pipeline.repro.report import decisive_check
    profile = dataclasses.replace(TINY, decisive_check=True)
    plan = [s.name for s in stages(profile, tmp_path, tmp_path / "out", ["50_60"])]
    check = {s.name: s for s in stages(profile, tmp_path, tmp_path / "out", ["50_60"])}[
        "check-50_60-select"]
    # Right after what it reads (train's and select's caches, the control), before the rest.
    i = plan.index("check-50_60-select")
    assert plan[i - 3:i] == ["cache-50_60-train", "cache-50_60-select",
                             "train-agg-50_60-latest-add"]
    assert {"cache-50_60-val", "train-agg-50_60-add"} <= set(plan[i:])
    assert plan[-1] == "eval-50_60"
    assert check.spec.split == "select" and len(check.spec.agg_ckpts) == 1
    assert check.spec.agg_ckpts[0].parent.name == "agg-50_60-latest-add"
    assert "check-50_60-select" not in [s.name for s in stages(TINY, tmp_path, tmp_path, ["50_60"])]

    def report(single: float, control: float) -> dict:
        return {"dataset": {"split": "select"},
                "methods": {"single_frame": {"means": {"minFDE6": single}},
                            "latest_only_learned_add": {"means": {"minFDE6": control}}}}
    assert decisive_check(report(4.0, 3.9))["in_regime"]  # 2.5% gain
    far = decisive_check(report(4.0, 2.0))
    assert not far["in_regime"] and far["gain"] == pytest.approx(0.5)


def test_save_state_copies_a_base_trainings_last_state_to_its_committed_folder(
        tmp_path, monkeypatch, capsys):
    import dataclasses

    import torch

    from pipeline.repro import command
    run = dataclasses.replace(TINY.runs[0], resume_from="data/weights/run/checkpoints/last.ckpt")
    monkeypatch.setitem(PROFILES, "tiny", dataclasses.replace(TINY, runs=(run,)))
    monkeypatch.setattr(command, "REPO_ROOT", tmp_path / "repo")
    argv = ["repro", "--profile", "tiny", "--work", str(tmp_path / "work"), "--save-state"]
    assert main(argv) == 0
    assert "train-base-50_60: no epoch trained yet" in capsys.readouterr().out
    folder = tmp_path / "work" / "checkpoints" / "base-50_60"
    (folder / "checkpoints").mkdir(parents=True)
    (folder / "logs" / "version_0").mkdir(parents=True)
    (folder / "logs" / "version_0" / "metrics.csv").write_text("epoch,val_minFDE\n4,1.0\n")
    torch.save({"epoch": 4}, folder / "checkpoints" / "last.ckpt")
    assert main(argv) == 0
    assert "epoch 4's state -> data/weights/run (commit it)" in capsys.readouterr().out
    kept = tmp_path / "repo" / "data" / "weights" / "run"
    for part in ("checkpoints/last.ckpt", "logs/version_0/metrics.csv"):
        assert (kept / part).read_bytes() == (folder / part).read_bytes()
    # A run folder behind the committed state (a bare machine's first minutes) leaves it be.
    torch.save({"epoch": 1}, folder / "checkpoints" / "last.ckpt")
    assert main(argv) == 0
    assert "already holds epoch 4's state" in capsys.readouterr().out
    assert torch.load(kept / "checkpoints" / "last.ckpt")["epoch"] == 4
    # Caught mid-write: one line, and the committed state stays as it was.
    (folder / "checkpoints" / "last.ckpt").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(InputError, match="last.ckpt: not a readable checkpoint"):
        main(argv)
    assert torch.load(kept / "checkpoints" / "last.ckpt")["epoch"] == 4
    assert not list((kept / "checkpoints").glob(".*"))


def test_a_null_reads_with_its_minimum_detectable_effect():
    from pipeline.repro.report import decision
    # Half-width 0.098 m = 1.96 standard errors of 0.05 m: the 80%-power MDE is 2.80 x 0.05.
    said = decision({"difference": 0.01, "low": -0.088, "high": 0.108})
    assert said.startswith("no resolved difference") and "0.140 m" in said
    assert decision({"difference": -0.2, "low": -0.3, "high": -0.1}).startswith("improvement")
    assert decision({"difference": 0.2, "low": 0.1, "high": 0.3}).startswith("degradation")

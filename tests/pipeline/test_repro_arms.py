"""Study v3's plan (``pipeline.repro.arms``): the arms, the choice, the kept decoders."""

from __future__ import annotations

import json

import pytest
from repro_testing import run_tiny_study

from pipeline.repro import arms
from pipeline.repro.command import side_by_side, stages
from pipeline.repro.profiles import V2, V3
from pipeline.shards.layout import SELECT_SPLIT


def names(plan):
    return [s.name for s in plan]


def test_v3_is_v2s_world_and_bases_with_a_grown_val():
    assert (V3.world_seed, V3.train, V3.select_fraction) == (V2.world_seed, V2.train,
                                                            V2.select_fraction)
    assert V3.val > V2.val
    assert [r.shipped for r in V3.runs] == [r.shipped for r in V2.runs]
    assert V3.agg_seeds == (2023, 2024, 2025) and V3.arms == ("refine", "propose")
    assert V3.protocol == "docs/repro-v3.md"


def test_the_plan_waits_for_the_choice_then_adds_dropout_and_val(tmp_path, monkeypatch):
    monkeypatch.setattr(arms, "REPO_ROOT", tmp_path / "repo")  # no decoder kept yet
    out = tmp_path / "out"
    plan = stages(V3, tmp_path, out, ["50_60"])
    listed = names(plan)
    assert listed[:4] == ["synth", "shards", "cache-50_60-train", "cache-50_60-select"]
    trained = [n for n in listed if n.startswith("train-agg")]
    assert len(trained) == 12 and listed[-1] == "choose-50_60"
    assert "cache-50_60-val" not in listed  # val's cache comes with its evaluation
    by_name = {s.name: s for s in plan}
    control = by_name["train-agg-50_60-propose-latest-s2024"].spec
    assert (control.inject, control.input, control.seed) == ("propose", "latest", 2024)
    assert control.select_agents == "cached" and control.frame_dropout == 0.0
    assert by_name["cache-50_60-select"].spec.agents == "scored"
    # The decoders of both arms train side by side, two at a time with --jobs 2.
    assert names(side_by_side(plan)[4]) == trained

    (out / f"50_60-{SELECT_SPLIT}.json").parent.mkdir(parents=True)
    (out / f"50_60-{SELECT_SPLIT}.json").write_text(json.dumps({"choice": "propose"}))
    plan = stages(V3, tmp_path, out, ["50_60"])
    by_name = {s.name: s for s in plan}
    dropout = [by_name[f"train-agg-50_60-propose-dropout-s{s}"].spec for s in V3.agg_seeds]
    assert all(d.frame_dropout == V3.frame_dropout and d.input == "temporal" for d in dropout)
    assert names(plan)[-2:] == ["cache-50_60-val", "eval-50_60"]
    assert by_name["cache-50_60-val"].spec.agents == "scored"
    evaluation = by_name["eval-50_60"].spec
    assert len(evaluation.decoders) == 15 and evaluation.split == "val"


def test_a_kept_decoder_is_used_and_not_retrained(tmp_path, monkeypatch):
    monkeypatch.setattr(arms, "REPO_ROOT", tmp_path / "repo")

    def stage():
        return {s.name: s for s in stages(V3, tmp_path, tmp_path / "out", ["50_60"])}[
            "train-agg-50_60-refine-s2023"]

    run_folder = stage().spec.out  # where train-agg writes it
    assert stage().keep_decoder and stage().output == run_folder / "agg.ckpt"
    run_folder.mkdir(parents=True)
    (run_folder / "agg.ckpt").write_bytes(b"weights")
    (run_folder / "metrics.json").write_text("{}")
    said = arms.keep_decoder(V3, "50_60", run_folder)
    kept = tmp_path / "repo" / "data" / "weights" / "v3-agg-50_60" / run_folder.name
    assert "commit it" in said and (kept / "agg.ckpt").read_bytes() == b"weights"
    sums = (kept.parent / "SHA256SUMS").read_text()
    assert sums.endswith(f"  {run_folder.name}/agg.ckpt\n")
    # The next plan (a bare machine's too) reads the kept file and trains nothing.
    assert stage().output == kept / "agg.ckpt" and not stage().keep_decoder


@pytest.mark.parametrize("inject,seed,control,dropout,name", [
    ("refine", 1, False, False, "refine-s1"), ("propose", 2, True, False, "propose-latest-s2"),
    ("refine", 3, False, True, "refine-dropout-s3")])
def test_decoder_names(inject, seed, control, dropout, name):
    assert arms.decoder_name(inject, seed, control, dropout) == name


def test_the_tiny_arms_study_runs_end_to_end(tmp_path, monkeypatch):
    from pipeline.repro.profiles import PROFILES

    profile = PROFILES["tiny-arms"]
    _, out, record = run_tiny_study("tiny-arms", tmp_path, monkeypatch)
    chosen = json.loads((out / f"50_60-{SELECT_SPLIT}.json").read_text())["choice"]
    dropout = [f"train-agg-50_60-{chosen}-dropout-s{s}" for s in profile.agg_seeds]
    assert {"choose-50_60", "cache-50_60-val", "eval-50_60", *dropout} <= set(record)
    report = json.loads((out / "50_60-val.json").read_text())
    assert set(report["scored"]["arms"]) == {"refine", "propose", f"{chosen}+dropout"}
    assert report["scored"]["arms"]["propose"]["seeds"] == list(profile.agg_seeds)
    assert set(report["scored"]["arms"]["refine"]["frames"]) == {"1", "5", "10"}
    kept = tmp_path / "repo" / "data" / "weights" / "tiny-arms-agg-50_60"
    assert len(list(kept.glob("*/agg.ckpt"))) == 10
    assert len((kept / "SHA256SUMS").read_text().splitlines()) == 10
    assert "## Study v3, 50_60 on `val`" in (out / profile.summary).read_text()
    # A bare machine (no run folders) finds every decoder kept and trains none.
    plan = stages(profile, tmp_path / "bare", out, ["50_60"])
    trainers = [s for s in plan if s.command == "train-agg"]
    assert len(trainers) == 10
    assert all(s.output.is_relative_to(kept) and not s.keep_decoder for s in trainers)
    # The choice was made from those kept decoders and is committed too, so neither train's
    # nor select's cache is built again: val's cache and its evaluation are all that run.
    assert {s.name: s for s in plan}["choose-50_60"].committed
    assert [s.name for s in plan if s.command == "cache-queries"] == ["cache-50_60-val"]
    (out / f"50_60-{SELECT_SPLIT}.json").unlink()
    replanned = names(stages(profile, tmp_path / "bare", out, ["50_60"]))
    assert {"cache-50_60-train", "cache-50_60-select", "choose-50_60"} <= set(replanned)


def test_a_profile_of_another_world_generates_it_and_splits_by_intent(tmp_path, monkeypatch):
    """Study v4's shape: the av2-like world through synth, eval-study reading its intent."""
    from dataclasses import replace

    from pipeline.synth.params import PRESETS

    monkeypatch.setattr(arms, "REPO_ROOT", tmp_path / "repo")
    out = tmp_path / "out"
    profile = replace(V3, name="v4-like", world=PRESETS["av2-like"])
    (out / f"50_60-{SELECT_SPLIT}.json").parent.mkdir(parents=True)
    (out / f"50_60-{SELECT_SPLIT}.json").write_text(json.dumps({"choice": "refine"}))
    by_name = {s.name: s for s in stages(profile, tmp_path, out, ["50_60"])}
    assert by_name["synth"].spec.world == PRESETS["av2-like"]
    assert "--world" not in by_name["synth"].argv and "--score-stationary" in by_name[
        "synth"].argv
    assert by_name["eval-50_60"].spec.world == tmp_path / "av2-synth"
    assert {s.name: s for s in stages(V3, tmp_path, out, ["50_60"])}[
        "eval-50_60"].spec.world is None

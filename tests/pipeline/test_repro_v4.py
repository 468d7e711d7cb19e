"""Study v4's plan (``docs/repro-v4.md``): the av2-like world, its base, refine and its
control, the decisive check, the pilot over clustered agents, and the mechanism rows."""

from __future__ import annotations

import json

import pytest
from repro_testing import run_tiny_study
from shared_fixtures import require

from model.errors import InputError
from pipeline.repro import arms
from pipeline.repro.command import stages
from pipeline.repro.profiles import PROFILES, V4
from pipeline.shards.layout import SELECT_SPLIT
from pipeline.synth.params import AV2_LIKE

V = "50_60"


def test_the_plan_is_the_protocols(tmp_path, monkeypatch):
    require("av2-fixtures")  # the likeness stage compares with the real scenes
    monkeypatch.setattr(arms, "REPO_ROOT", tmp_path / "repo")
    plan = stages(V4, tmp_path, tmp_path / "out", [V])
    by_name = {s.name: s for s in plan}
    synth = by_name["synth"].spec
    assert (synth.seed, synth.train, synth.val, synth.world) == (3517, 2240, 3000, AV2_LIKE)
    likeness = by_name["likeness"].spec  # the world's rows against the real fixtures
    assert (likeness.root, likeness.json) == (synth.out, tmp_path / "out" / "likeness.json")
    assert [s.name for s in plan[:3]] == ["synth", "likeness", "shards"]
    base = by_name[f"train-base-{V}"].spec
    assert (base.epochs, base.max_train_windows, base.batch_size, base.devices) == (
        32, 2600, 4, "2")
    assert (base.train_agents, base.warmup, base.clip, base.open_shards) == (
        "all", 0.05, 5.0, 8)
    assert by_name[f"train-base-{V}"].keep is not None  # resumes from a committed state
    assert by_name[f"cache-{V}-train"].spec.limit == 450
    assert by_name[f"cache-{V}-{SELECT_SPLIT}"].spec.agents == "scored"
    trained = [s for s in plan if s.command == "train-agg"]
    assert len(trained) == 6 and {s.spec.inject for s in trained} == {"refine"}
    assert sorted(s.spec.input for s in trained) == ["latest"] * 3 + ["temporal"] * 3
    # The decisive check reads seed 2023's control and runs before the other seeds train.
    listed = [s.name for s in plan]
    check = by_name[f"check-{V}-{SELECT_SPLIT}"]
    control = by_name[f"train-agg-{V}-refine-latest-s2023"]
    assert listed.index(check.name) == listed.index(control.name) + 1
    assert check.spec.agg_ckpts == (control.output,)
    assert listed[-1] == f"choose-{V}"  # val waits for the choice and the pilot


def write_select(out, sd, design, agents=5712, scenarios=224, target=0.005):
    path = out / f"{V}-{SELECT_SPLIT}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"choice": "refine", "scored": {
        "mde_target": target, "agents": agents, "scenarios": scenarios,
        "arms": {"refine": {"b": {"agent_sd": sd, "design_effect": design}}}}}))
    return path


def test_the_pilot_counts_scenarios_of_clustered_agents(tmp_path):
    # (2.80 x 0.3 / 0.005)^2 = 28,224 agents, x 1.5 for clustering, over 25.5 agents a
    # scenario = 1,660.2, x 1.15 = 1,909.3
    assert arms.pilot_size(write_select(tmp_path, 0.3, 1.5), "refine") == 1910
    # A design effect below 1 is taken as 1 (v3's rule): 1,106.8 x 1.15
    assert arms.pilot_size(write_select(tmp_path, 0.3, 0.8), "refine") == 1273


def test_after_the_pilot_val_is_cached_lagged_and_scored_with_the_mechanism_rows(
        tmp_path, monkeypatch):
    monkeypatch.setattr(arms, "REPO_ROOT", tmp_path / "repo")
    out = tmp_path / "out"
    write_select(out, 0.3, 1.5)
    plan = stages(V4, tmp_path, out, [V])
    names = [s.name for s in plan]
    assert {f"cache-{V}-val", f"cache-{V}-lag1-val"} <= set(names)
    assert names[-2:] == [f"eval-{V}", f"eval-{V}-rows"]
    by_name = {s.name: s for s in plan}
    assert by_name[f"eval-{V}"].spec.world == tmp_path / "av2-synth"  # the intent split
    assert by_name[f"eval-{V}"].spec.frames == (10,)
    rows = by_name[f"eval-{V}-rows"].spec
    assert len(rows.agg_ckpts) == 2 and rows.previous_cache == tmp_path / "cache"
    assert not any("dropout" in n for n in names)
    write_select(out, 0.5, 2.0)  # about 7,100 scenarios
    with pytest.raises(InputError, match="the pilot rule .* needs 7[0-9]{3} val sequences"):
        stages(V4, tmp_path, out, [V])


def test_the_tiny_v4_study_runs_end_to_end(tmp_path, monkeypatch):
    require("av2-fixtures")
    profile = PROFILES["tiny-v4"]
    work, out, record = run_tiny_study("tiny-v4", tmp_path, monkeypatch)
    assert {f"check-{V}-{SELECT_SPLIT}", f"choose-{V}", f"eval-{V}", f"eval-{V}-rows"} <= set(
        record)
    assert json.loads((work / "av2-synth" / "synth.json").read_text())["world"]
    rows = json.loads((out / "likeness.json").read_text())["rows"]
    assert {r["key"] for r in rows} >= {"tracks", "scored", "churn"}
    report = json.loads((out / f"{V}-val.json").read_text())
    assert report["study"] == "v4" and set(report["scored"]["arms"]) == {"refine"}
    assert report["scored"]["arms"]["refine"]["seeds"] == list(profile.agg_seeds)
    assert "stop" in report["intent"]["rates"]
    rows = json.loads((out / f"{V}-val-rows.json").read_text())
    assert "across_caches" in rows["diagnostics"]["consistency_m"]
    kept = tmp_path / "repo" / "data" / "weights" / f"tiny-v4-agg-{V}"
    assert len(list(kept.glob("*/agg.ckpt"))) == 2 * len(profile.agg_seeds)

"""Study AV1's plan (``docs/repro-av1.md``): its world, base, arms, decisive check and pilot."""

from __future__ import annotations

import json

import pytest
from repro_testing import run_tiny_study

from model.errors import InputError
from pipeline.repro import arms
from pipeline.repro.command import check_shipped, seed_stages, stages
from pipeline.repro.profiles import AV1, PROFILES
from pipeline.shards.layout import SELECT_SPLIT

V = "av1_20_30"


def test_the_plan_is_the_protocols(tmp_path, monkeypatch):
    monkeypatch.setattr(arms, "REPO_ROOT", tmp_path / "repo")
    out = tmp_path / "out"
    plan = stages(AV1, tmp_path, out, [V])
    by_name = {s.name: s for s in plan}
    synth, shards = by_name["synth"].spec, by_name["shards"].spec
    assert (synth.format, synth.seed, synth.train, synth.val) == ("av1", 8209, 2240, 13484)
    assert synth.grow and "--grow" in by_name["synth"].argv  # val grew by Amendment 1
    assert shards.format == "av1" and shards.select_fraction == 0.1
    # The base is committed with the hash the profile names, and used unless retrained.
    check_shipped(list(AV1.runs))
    assert f"train-base-{V}" not in by_name
    retrain = {s.name: s for s in stages(AV1, tmp_path, out, [V], retrain=True)}
    base = retrain[f"train-base-{V}"].spec
    assert (base.base, base.epochs, base.max_train_windows, base.batch_size) == (
        "mmtrans", 32, 2600, 8)
    assert (base.warmup, base.clip, base.open_shards, base.devices) == (0.05, 5.0, 8, "2")
    # The seed rule's two further seeds (`repro --seeds`), the base's recipe, epoch seeds.
    seeds = [s for s in seed_stages(AV1, tmp_path, out, AV1.runs[0]) if s.command == "train-base"]
    assert [(s.spec.seed, s.spec.epochs, s.spec.base) for s in seeds] == [
        (2024, 32, "mmtrans"), (2025, 32, "mmtrans")]
    assert all("--epoch-seeds" in s.argv and s.spec.max_train_windows == 2600 for s in seeds)
    trained = [s for s in plan if s.command == "train-agg"]
    assert len(trained) == 9
    assert {(s.spec.agg, s.spec.input) for s in trained} == {
        ("add", "temporal"), ("mean", "temporal"), ("add", "latest")}
    assert all(s.spec.epochs == 40 and s.spec.inject == "refine" for s in trained)
    # The decisive check reads the first control, and runs before any other decoder.
    listed = [s.name for s in plan]
    check = by_name[f"check-{V}-{SELECT_SPLIT}"]
    assert listed.index(check.name) == listed.index(f"train-agg-{V}-add-latest-s2023") + 1
    assert check.spec.agg_ckpts == (by_name[f"train-agg-{V}-add-latest-s2023"].output,)
    assert listed[-1] == f"choose-{V}"


def write_select(out, sd, target):
    (out / f"{V}-{SELECT_SPLIT}.json").parent.mkdir(parents=True, exist_ok=True)
    (out / f"{V}-{SELECT_SPLIT}.json").write_text(json.dumps({
        "choice": "add", "scored": {
            "mde_target": target, "agents": 224, "scenarios": 224,
            # One AGENT a sequence: the design effect is not read (a bootstrap's is noise).
            "arms": {"add": {"b": {"agent_sd": sd, "design_effect": 1.3}}}}}))


def test_the_pilot_rule_stops_the_plan_before_val_when_val_is_too_small(tmp_path, monkeypatch):
    monkeypatch.setattr(arms, "REPO_ROOT", tmp_path / "repo")
    out = tmp_path / "out"
    write_select(out, sd=0.29, target=0.0175)  # the demo's figures: 2,153 x 1.15 = 2,476
    assert arms.pilot_size(out / f"{V}-{SELECT_SPLIT}.json", "add") == 2476
    plan = stages(AV1, tmp_path, out, [V])
    names = [s.name for s in plan]
    assert f"cache-{V}-val" in names and names[-2:] == [f"eval-{V}", f"eval-{V}-rows"]
    rows = {s.name: s for s in plan}[f"eval-{V}-rows"].spec
    assert len(rows.agg_ckpts) == 3  # seed 2023's add, mean and control
    assert not any("dropout" in n for n in names)
    write_select(out, sd=0.5, target=0.012)  # needs about 12,000
    with pytest.raises(InputError, match="the pilot rule .* needs 1[0-9]{4} val sequences"):
        stages(AV1, tmp_path, out, [V])


def test_the_tiny_av1_study_runs_end_to_end(tmp_path, monkeypatch):
    profile = PROFILES["tiny-av1"]
    _, out, record = run_tiny_study("tiny-av1", tmp_path, monkeypatch)
    assert {f"check-{V}-{SELECT_SPLIT}", f"choose-{V}", f"eval-{V}", f"eval-{V}-rows"} <= set(
        record)
    report = json.loads((out / f"{V}-val.json").read_text())
    assert report["study"] == "AV1" and set(report["scored"]["arms"]) == {"add", "mean"}
    assert report["scored"]["arms"]["mean"]["seeds"] == list(profile.agg_seeds)
    rows = json.loads((out / f"{V}-val-rows.json").read_text())
    assert rows["tables"]["main"]["paper"]["table"] == "VIII"
    kept = tmp_path / "repo" / "data" / "weights" / f"tiny-av1-agg-{V}"
    assert len(list(kept.glob("*/agg.ckpt"))) == 3 * len(profile.agg_seeds)
    assert "## Study AV1, av1_20_30 on `val`" in (out / profile.summary).read_text()

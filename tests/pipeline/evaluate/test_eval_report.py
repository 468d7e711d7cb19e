import json

import numpy as np
import pytest

from model.variant import V40_70, V50_60
from pipeline.evaluate import DatasetInfo, EvaluationError, build_report, evaluate, write_report
from pipeline.evaluate.baselines import BASELINES, softmax
from pipeline.evaluate.metrics import METRICS, agent_metrics
from pipeline.evaluate.report import BASELINE, LEARNED_ADD, LEARNED_CROSS_ATTN, LEARNED_MEAN

DATASET = DatasetInfo(split="val", num_scenarios=24, synthetic=True, source="synth seed 7")


def streaming_case(variant, s=24, seed=0):
    rng = np.random.default_rng(seed)
    m, k, h = variant.num_frames, variant.num_modes, variant.eval_steps
    gt = rng.normal(1.0, 0.3, size=(s, h, 2)).cumsum(axis=1)
    spread = np.linspace(0.0, 3.0, h)[:, None]
    cand = gt[:, None, None] + rng.normal(size=(s, m, k, 1, 2)) * spread
    logits = rng.normal(size=(s, m, k))
    learned = {name: (gt[:, None] + rng.normal(size=(s, k, 1, 2)) * spread * f,
                      rng.normal(size=(s, k)))
               for name, f in ((LEARNED_ADD, 0.6), (LEARNED_CROSS_ATTN, 0.8),
                               (LEARNED_MEAN, 1.2))}
    ids = [f"scenario-{i:03d}" for i in range(s)]
    return cand.astype(np.float32), logits, gt, learned, ids


def test_evaluate_scores_every_row_and_the_baseline_is_the_latest_frame():
    cand, logits, gt, learned, ids = streaming_case(V50_60)
    mask = np.ones(gt.shape[:2], dtype=bool)
    mask[5] = False
    ev = evaluate(V50_60, cand, logits, gt, mask, learned, ids, DATASET, n_resamples=200,
                  chunk=10)
    assert set(ev.rows) == {BASELINE, *BASELINES, *learned}
    assert ev.scenario_ids == ids[:5] + ids[6:] and ev.kept.sum() == 23
    keep = ev.kept
    base = agent_metrics(cand[keep, -1], softmax(logits[keep, -1]), gt[keep])
    nms_traj, nms_prob = BASELINES["nms"](cand[keep], logits[keep])
    nms = agent_metrics(nms_traj, nms_prob, gt[keep])
    for name in METRICS:
        np.testing.assert_allclose(ev.rows[BASELINE][name], base[name])
        np.testing.assert_allclose(ev.rows["nms"][name], nms[name])
    r = ev.report
    assert r["num_scenarios_scored"] == 23 and r["num_scenarios_dropped"] == 1
    assert r["methods"][BASELINE]["means"]["minFDE6"] == pytest.approx(base["minFDE6"].mean())
    assert r["tables"]["main"]["rows"] == [BASELINE, LEARNED_ADD]
    assert r["tables"]["learned_aggregation"]["rows"] == [BASELINE, *learned]
    assert r["tables"]["trajectory_aggregation"]["rows"] == [BASELINE, *BASELINES]


def test_report_files_hold_every_row_and_the_papers_labelled_figures(tmp_path):
    cand, logits, gt, learned, ids = streaming_case(V50_60)
    figure = tmp_path / "reports" / "figures" / "case-0.png"
    ev = evaluate(V50_60, cand, logits, gt, None, learned, ids, DATASET, n_resamples=200,
                  figures=[figure])
    md_path, json_path = write_report(ev.report, tmp_path / "reports")
    assert md_path.name == "50_60-val.md" and json_path.name == "50_60-val.json"
    md = md_path.read_text()
    data = json.loads(json_path.read_text())
    for name in ev.rows:
        assert f"(`{name}`)" in md  # a table row
        assert name in data["methods"]
        if name != BASELINE:
            assert f"| `{name}` |" in md  # its paired differences and miss counts
            assert set(data["paired_differences"][name]) == set(METRICS)
            assert name in data["miss_counts"]
    # Paper figures: present, and labelled as the paper's.
    assert md.count("the paper's figures, not ours") == 4  # Tables I, II, III and VII
    assert "| QCNet + TempEns w/ Top-K | 0.72 | 1.65 | 24.80% | top_k |" in md
    assert "| LearnAgg w/ ElementWiseAdd | 0.48 | 0.94 | 9.57% | learned_add |" in md
    paper = data["tables"]["trajectory_aggregation"]["paper"]
    assert paper["table"] == "I" and paper["source"] == "the paper's figures, not ours"
    assert paper["rows"][0] == {"name": "QCNet", "minADE": 0.5, "minFDE": 0.99,
                                "MissRate": 0.1073, "ours": BASELINE}
    # The dataset description and a figure link relative to the report.
    assert data["dataset"] == {"split": "val", "num_scenarios": 24, "synthetic": True,
                               "source": "synth seed 7", "notes": ""}
    assert "synthetic, split `val`, 24 scenarios (synth seed 7)" in md
    assert "](figures/case-0.png)" in md


def test_v40_70_report_uses_the_40_70_figures(tmp_path):
    cand, logits, gt, learned, ids = streaming_case(V40_70, s=12)
    ev = evaluate(V40_70, cand, logits, gt, None, {LEARNED_ADD: learned[LEARNED_ADD]}, ids,
                  DATASET, n_resamples=100)
    r = ev.report
    assert r["variant"]["eval_interval"] == [0, 60]
    assert r["tables"]["main"]["paper"]["table"] == "IV"
    assert r["tables"]["trajectory_aggregation"]["paper"] is None
    assert [b["table"] for b in r["paper_context"]] == ["V"]
    md_path, _ = write_report(r, tmp_path)
    assert md_path.name == "40_70-val.md"
    assert "| QCNet - (40/70) | 0.68 | 1.32 | 17.00% | single_frame |" in md_path.read_text()


def test_build_report_from_rows():
    rng = np.random.default_rng(4)
    rows = {name: {m: rng.random(30) for m in METRICS}
            for name in (BASELINE, "top_k", "my_decoder")}
    r = build_report(V50_60, rows, dataset=DATASET, n_resamples=100)
    assert r["methods"]["my_decoder"]["kind"] == "learned"
    assert r["tables"]["main"]["rows"] == [BASELINE, "my_decoder"]
    with pytest.raises(EvaluationError, match="baseline"):
        build_report(V50_60, {"top_k": rows["top_k"]}, dataset=DATASET)


def test_evaluate_rejects_bad_inputs():
    cand, logits, gt, learned, ids = streaming_case(V50_60, s=6)
    args = dict(learned=learned, scenario_ids=ids, dataset=DATASET, n_resamples=50)
    with pytest.raises(EvaluationError, match="no ground truth"):
        evaluate(V50_60, cand, logits, None, None, **args)
    with pytest.raises(EvaluationError, match="valid ground-truth step"):
        evaluate(V50_60, cand, logits, gt, np.zeros(gt.shape[:2], dtype=bool), **args)
    with pytest.raises(EvaluationError, match="candidates"):
        evaluate(V40_70, cand, logits, gt, None, **args)  # H = 50, not 60
    with pytest.raises(EvaluationError, match="logits"):
        evaluate(V50_60, cand, logits[:, :9], gt, None, **args)
    with pytest.raises(EvaluationError, match="scenario ids"):
        evaluate(V50_60, cand, logits, gt, None, **{**args, "scenario_ids": ids[:5]})
    nan = {**learned, LEARNED_ADD: (learned[LEARNED_ADD][0].copy(), learned[LEARNED_ADD][1])}
    nan[LEARNED_ADD][0][2, 1, 3, 0] = np.nan
    with pytest.raises(EvaluationError, match="learned_add trajectories.*not finite"):
        evaluate(V50_60, cand, logits, gt, None, **{**args, "learned": nan})
    with pytest.raises(EvaluationError, match="clashes"):
        evaluate(V50_60, cand, logits, gt, None,
                 **{**args, "learned": {"nms": learned[LEARNED_ADD]}})


def test_markdown_names_each_selection_split_by_its_shards_and_flags_the_scored_one():
    from pipeline.evaluate.report import to_markdown
    cand, logits, gt, learned, ids = streaming_case(V50_60)
    report = evaluate(V50_60, cand, logits, gt, None, learned, ids, DATASET,
                      n_resamples=50).report

    def split(name, fingerprint, seed=6113):
        return {"split": name, "shard_fingerprint": fingerprint, "world_seed": seed}
    val, select = split("val", "a" * 64), split("select", "c" * 64)
    md = to_markdown({**report, "selection": {"scored": val, "base": select,
                                              "decoders": {LEARNED_ADD: select}}})
    assert (f"the base: `select` (world seed 6113, shards `cccccccc`); `{LEARNED_ADD}`: "
            "`select` (world seed 6113, shards `cccccccc`); scored on `val` (world seed "
            "6113, shards `aaaaaaaa`).") in md
    assert "optimistic" not in md and "may be" not in md
    assert "Nothing was chosen on `val`, the split scored here." in md
    # Chosen on the same shards: flagged, whatever the names.
    md = to_markdown({**report, "selection": {"scored": val, "base": None,
                                              "decoders": {LEARNED_ADD: val}}})
    assert "the base: unknown (trained elsewhere)" in md
    assert f"`{LEARNED_ADD}` chosen on the scored split itself" in md
    assert "Nothing was chosen" not in md
    # A base of unknown selection: nothing said either way of it.
    md = to_markdown({**report, "selection": {"scored": val, "base": None,
                                              "decoders": {LEARNED_ADD: select}}})
    assert "optimistic" not in md and "Nothing was chosen" not in md
    # Another world's val (the case): the same name, other shards, not flagged.
    other = split("val", "b" * 64, seed=None)
    md = to_markdown({**report, "selection": {"scored": val, "base": None,
                                              "decoders": {LEARNED_ADD: other}}})
    assert "`val` (shards `bbbbbbbb`)" in md and "optimistic" not in md
    # Shards not recorded (a report from before, with bare names): it may be the same split.
    md = to_markdown({**report, "selection": {"scored": val, "base": "select",
                                              "decoders": {LEARNED_ADD: "val"}}})
    assert "the base: `select` (shards not recorded)" in md
    assert f"`{LEARNED_ADD}`: chosen on a split of the scored one's name" in md
    assert "optimistic" not in md


def test_a_latest_frame_control_gets_its_paired_contrast():
    from pipeline.evaluate.report import LATEST_ONLY, to_markdown
    cand, logits, gt, learned, ids = streaming_case(V50_60)
    control = LATEST_ONLY + LEARNED_ADD
    learned[control] = (cand[:, -1], logits[:, -1])  # the latest frame's own modes
    ev = evaluate(V50_60, cand, logits, gt, None, learned, ids, DATASET, n_resamples=200)
    contrast = ev.report["contrasts"][LEARNED_ADD]
    assert contrast["control"] == control and set(ev.report["contrasts"]) == {LEARNED_ADD}
    # The control equals the baseline here, so the contrast is the baseline difference.
    expected = ev.report["paired_differences"][LEARNED_ADD]["minFDE6"]
    assert contrast["minFDE6"]["difference"] == pytest.approx(expected["difference"])
    assert contrast["minFDE6"]["low"] == pytest.approx(expected["low"])
    assert control in ev.report["tables"]["learned_aggregation"]["rows"]
    md = to_markdown(ev.report)
    assert f"| `{LEARNED_ADD}` - `{control}` |" in md


def test_the_first_lines_name_the_base_and_whether_it_passes_the_collapse_rule():
    from pipeline.evaluate.diagnostics import base_coverage
    from pipeline.evaluate.report import _base_line, to_markdown
    cand, logits, gt, learned, ids = streaming_case(V50_60)
    report = evaluate(V50_60, cand, logits, gt, None, learned, ids, DATASET,
                      n_resamples=50).report
    base = {"path": "data/weights/b/base.ckpt", "sha256": "799944f4" + "0" * 56}
    md = to_markdown({**report, "base": base, "selection": {
        "scored": {"split": "val", "shard_fingerprint": "a" * 64, "world_seed": 1},
        "base": None, "decoders": {}}}).splitlines()
    assert md[2] == "- Base checkpoint: `data/weights/b/base.ckpt`, sha256 `799944f40000…`."
    assert md[3].startswith("- Selection:")
    coverage = base_coverage(cand, logits, gt, np.ones(gt.shape[:2], bool))
    for collapsed, says in ((False, "its 6 modes pass the collapse rule"),
                            (True, "its 6 modes are **collapsed** by the collapse rule")):
        line = _base_line(base, {"base_coverage": {**coverage, "collapsed": collapsed}})
        assert says in line and f"{coverage['fde6_over_fde1']:.2f}" in line

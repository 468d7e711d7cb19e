"""Model and dual ensembling: the Table VII rows, their report table, and the chain end to end
(``cache-ensemble`` -> ``train-agg --input model|dual`` -> ``eval-val``) with tiny bases."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from av2_testing import replicate_fixtures, tiny_base_config

from model.aggregation.card import ProvenanceError
from model.aggregation.checkpoint import load_aggregation
from model.checkpoint import sha256_file
from model.errors import InputError
from model.qcnet.checkpoint import save_base
from model.qcnet.network import QCNet
from model.variant import V50_60
from pipeline.cache.reader import QueryCache, cache_fingerprint
from pipeline.cache.store import cache_path
from pipeline.cli import main
from pipeline.ensemble.members import member_cache_root, member_name
from pipeline.evaluate import DatasetInfo, EvaluationError, evaluate, write_report
from pipeline.evaluate.baselines import kmeans, softmax
from pipeline.evaluate.metrics import METRICS, agent_metrics
from pipeline.evaluate.report import BASELINE, LEARNED_ADD, MODEL_ENS, learned_row

DATASET = DatasetInfo(split="val", num_scenarios=16, synthetic=True)
MEMBERS = [{"name": f"base-s{i}", "base_sha256": f"{i}" * 64} for i in range(3)]
MODEL_ADD, DUAL_ADD = learned_row("model", "add"), learned_row("dual", "add")


def ensemble_case(s: int = 16, r: int = 3, seed: int = 0):
    """M frames of the primary, R models' latest frames (the primary's first), learned rows."""
    rng = np.random.default_rng(seed)
    m, k, h = V50_60.num_frames, V50_60.num_modes, V50_60.eval_steps
    gt = rng.normal(1.0, 0.3, size=(s, h, 2)).cumsum(axis=1)
    spread = np.linspace(0.0, 3.0, h)[:, None]
    cand = gt[:, None, None] + rng.normal(size=(s, m, k, 1, 2)) * spread
    logits = rng.normal(size=(s, m, k))
    models = gt[:, None, None] + rng.normal(size=(s, r, k, 1, 2)) * spread
    models[:, 0], model_logits = cand[:, -1], rng.normal(size=(s, r, k))
    model_logits[:, 0] = logits[:, -1]
    learned = {name: (gt[:, None] + rng.normal(size=(s, k, 1, 2)) * spread * f,
                      rng.normal(size=(s, k)))
               for name, f in ((LEARNED_ADD, 0.6), (MODEL_ADD, 0.7), (DUAL_ADD, 0.5))}
    return cand, logits, gt, learned, (models, model_logits), [f"s{i:03d}" for i in range(s)]


def test_model_ensemble_kmeans_pools_the_models_modes():
    cand, logits, gt, learned, ensemble, ids = ensemble_case()
    ev = evaluate(V50_60, cand, logits, gt, None, learned, ids, DATASET, ensemble=ensemble,
                  ensemble_members=MEMBERS, n_resamples=100)
    models, model_logits = ensemble
    s, r, k = model_logits.shape
    # K-means over the R x K candidates concatenated, each model's softmax shared out by R.
    pooled = np.log(softmax(model_logits) / r).reshape(s, 1, r * k)
    traj, prob = kmeans(models.reshape(s, 1, r * k, *models.shape[-2:]), pooled, num_modes=k)
    np.testing.assert_allclose(prob, kmeans(models, model_logits)[1])
    reference = agent_metrics(traj, prob, gt)
    for metric in METRICS:
        np.testing.assert_allclose(ev.rows[MODEL_ENS + "kmeans"][metric], reference[metric])
    assert ev.report["methods"][MODEL_ENS + "kmeans"]["kind"] == "model_ensemble"
    assert ev.report["methods"][DUAL_ADD]["kind"] == "dual_ensemble"


def test_report_has_the_ensembling_table_beside_the_papers(tmp_path):
    cand, logits, gt, learned, ensemble, ids = ensemble_case()
    ev = evaluate(V50_60, cand, logits, gt, None, learned, ids, DATASET, ensemble=ensemble,
                  ensemble_members=MEMBERS, n_resamples=100)
    tables = ev.report["tables"]
    assert tables["ensembling"]["rows"] == [BASELINE, MODEL_ENS + "kmeans",
                                            MODEL_ENS + "weighted_kmeans", MODEL_ADD,
                                            LEARNED_ADD, DUAL_ADD]
    assert tables["learned_aggregation"]["rows"] == [BASELINE, LEARNED_ADD]
    assert tables["ensembling"]["paper"]["table"] == "VII"
    assert ev.report["paper_context"] == []  # Table VII moved beside ours
    md_path, json_path = write_report(ev.report, tmp_path, "50_60-val-ensemble")
    md = md_path.read_text()
    assert json_path.name == "50_60-val-ensemble.json"
    assert "## Model and dual ensembling (like the paper's Table VII)" in md
    assert "| minFDE6 vs baseline [95% CI] |" in md
    diff = ev.report["paired_differences"][DUAL_ADD]["minFDE6"]
    assert (f"| ModelEns & TempEns w/ LearnAgg (element-wise add) (`{DUAL_ADD}`) |" in md
            and f"{diff['difference']:+.3f}" in md)
    assert "| + ModelEns w/ LearnAgg | 0.49 | 0.96 | 9.84% | model_ens_learned_add |" in md
    assert "| + ModelEns & TempEns w/ LearnAgg | 0.48 | 0.94 | 9.52% | dual_ens_learned_add |" in md
    assert md.count("the paper's figures, not ours") == 4  # Tables I, II, III and VII
    assert "Model ensemble: 3 bases, the primary first" in md and "`base-s1` (111111111111)" in md


def test_evaluate_checks_the_ensemble_arrays():
    cand, logits, gt, learned, (models, model_logits), ids = ensemble_case(s=4)
    with pytest.raises(EvaluationError, match="ensemble candidates"):
        evaluate(V50_60, cand, logits, gt, None, learned, ids, DATASET,
                 ensemble=(models[:, :, :5], model_logits))
    with pytest.raises(EvaluationError, match="ensemble logits"):
        evaluate(V50_60, cand, logits, gt, None, learned, ids, DATASET,
                 ensemble=(models, model_logits[:, :2]))
    with pytest.raises(EvaluationError, match="clashes"):
        evaluate(V50_60, cand, logits, gt, None, {MODEL_ENS + "kmeans": learned[LEARNED_ADD]},
                 ids, DATASET, ensemble=(models, model_logits))


# One step of training: enough for a checkpoint with every field.
TRAIN = ["--epochs", "1", "--max-train-samples", "8", "--batch-size", "8", "--accelerator",
         "cpu", "--devices", "1"]


@pytest.fixture(scope="module")
def world(tmp_path_factory, scheduler):
    """Two tiny bases cached by ``cache-ensemble`` (the primary's cache under the ensemble
    root too) and the temporal, model and dual decoders trained on them."""
    base = tmp_path_factory.mktemp("ensemble")
    replicate_fixtures(base / "av2" / "train", 1, tag="train")
    replicate_fixtures(base / "av2" / "val", 1, tag="val")
    shards = base / "shards"
    assert main(["shards", "--root", str(base / "av2"), "--out", str(shards),
                 "--scheduler", scheduler]) == 0
    ckpts = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        ckpts.append(save_base(QCNet(tiny_base_config(V50_60)), base / f"s{seed}" / "base.ckpt"))
    ens = base / "ens"
    assert main(["cache-ensemble", "--base-ckpts", *map(str, ckpts), "--out", str(ens),
                 "--scheduler", scheduler, "--", "--variant", "50_60",
                 "--shards", str(shards)]) == 0
    primary = ["--cache", str(member_cache_root(ens, ckpts[0])), "--base-ckpt", str(ckpts[0])]
    members = ["--ensemble-base-ckpts", str(ckpts[1]), "--ensemble-cache", str(ens)]
    aggs = {"temporal": base / "agg-add"}
    assert main(["train-agg", *primary, "--out", str(aggs["temporal"]), *TRAIN]) == 0
    for kind in ("model", "dual"):
        aggs[kind] = base / f"agg-{kind}"
        assert main(["train-agg", *primary, *members, "--input", kind, "--out",
                     str(aggs[kind]), *TRAIN]) == 0
    return {"base": base, "shards": shards, "ckpts": ckpts, "ens": ens, "primary": primary,
            "members": members, "aggs": {k: v / "agg.ckpt" for k, v in aggs.items()}}


def test_ensemble_decoders_record_every_base_and_cache(world):
    ckpts, ens = world["ckpts"], world["ens"]
    decoder, card = load_aggregation(world["aggs"]["dual"], expect_base_sha=sha256_file(
        ckpts[0]))
    assert card.input == "dual"
    member_caches = [QueryCache(cache_path(member_cache_root(ens, ckpts[1]), V50_60, split))
                     for split in ("train", "val")]
    assert card.ensemble == ({
        "name": member_name(ckpts[1]), "base_sha256": sha256_file(ckpts[1]),
        "cache_fingerprint": cache_fingerprint(member_caches[0]),
        "val_cache_fingerprint": cache_fingerprint(member_caches[1])},)
    assert (world["aggs"]["dual"].parent / "checkpoints" / "last.ckpt").is_file()
    card.check_ensemble([{"base_sha256": sha256_file(ckpts[1])}], "dual")
    with pytest.raises(ProvenanceError, match="another set of bases"):
        card.check_ensemble([{"base_sha256": "f" * 64}], "dual")
    with pytest.raises(ProvenanceError, match="another set of bases"):
        card.check_ensemble([], "dual")
    # A temporal decoder has no other members.
    _, temporal = load_aggregation(world["aggs"]["temporal"])
    assert temporal.input == "temporal" and temporal.ensemble == ()


def eval_args(world, *extra: str) -> list[str]:
    return ["eval-val", *world["primary"], "--shards", str(world["shards"]), "--out",
            str(world["base"] / "reports"), "--n-resamples", "100", "--num-figures", "1", *extra]


def test_eval_val_writes_the_ensembling_table(world):
    aggs = world["aggs"]
    assert main(eval_args(world, *world["members"], "--agg-ckpts", *map(str, aggs.values()),
                          "--name", "50_60-val-ensemble")) == 0
    reports = world["base"] / "reports"
    report = json.loads((reports / "50_60-val-ensemble.json").read_text())
    assert report["tables"]["ensembling"]["rows"] == [
        BASELINE, MODEL_ENS + "kmeans", MODEL_ENS + "weighted_kmeans", MODEL_ADD, LEARNED_ADD,
        DUAL_ADD]
    assert [m["name"] for m in report["ensemble_members"]] == [
        member_name(c) for c in world["ckpts"]]
    assert report["num_scenarios_scored"] == 4
    md = (reports / "50_60-val-ensemble.md").read_text()
    assert "## Model and dual ensembling" in md and f"(`{DUAL_ADD}`)" in md
    assert (reports / "figures" / "50_60-val-ensemble-bars.png").stat().st_size > 0


def test_eval_refuses_an_ensemble_decoder_without_its_bases(world):
    with pytest.raises(EvaluationError, match="pass its other bases"):
        main(eval_args(world, "--agg-ckpts", str(world["aggs"]["model"])))


def test_train_agg_checks_the_input_against_the_members(world):
    with pytest.raises(InputError, match="--input model needs --ensemble-base-ckpts"):
        main(["train-agg", *world["primary"], "--input", "model", *TRAIN])
    with pytest.raises(InputError, match="needs --input model or dual"):
        main(["train-agg", *world["primary"], *world["members"], *TRAIN])
    with pytest.raises(InputError, match="needs --input model or dual"):
        main(["train-agg", *world["primary"], *world["members"], "--input", "latest", *TRAIN])

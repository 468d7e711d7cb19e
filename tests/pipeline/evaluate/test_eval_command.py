"""``eval-val`` and ``submit`` end to end on the real fixtures, with a tiny random base."""

from __future__ import annotations

import dataclasses
import json

import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
import torch
from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission
from av2_testing import replicate_fixtures, tiny_base_config

from model.aggregation.checkpoint import init_from_base, read_base_decoder, save_aggregation
from model.aggregation.decoder import AggregationDecoder
from model.checkpoint import sha256_file
from model.qcnet.checkpoint import save_base
from model.qcnet.network import QCNet
from model.variant import BENCHMARK_OBSERVED, V40_70, V50_60
from pipeline.cache.store import CacheMismatchError
from pipeline.cli import main
from pipeline.evaluate.errors import EvaluationError


def truncate_to_test(split_dir) -> None:
    """Turn replicated scenarios into test-split files: only the observed steps remain."""
    for parquet in split_dir.glob("*/scenario_*.parquet"):
        table = pq.read_table(parquet)
        pq.write_table(table.filter(pc.less(table["timestep"], BENCHMARK_OBSERVED)), parquet)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    base = tmp_path_factory.mktemp("eval")
    av2 = base / "av2"
    replicate_fixtures(av2 / "train", 1, tag="train")
    replicate_fixtures(av2 / "val", 1, tag="val")
    replicate_fixtures(av2 / "test", 1, tag="test")
    truncate_to_test(av2 / "test")
    assert main(["shards", "--root", str(av2), "--out", str(base / "shards"),
                 "--workers", "1"]) == 0
    ckpts = {}
    for name, variant, seed in (("base", V50_60, 0), ("other", V50_60, 1), ("base40", V40_70, 2)):
        torch.manual_seed(seed)
        ckpts[name] = save_base(QCNet(tiny_base_config(variant)), base / f"{name}.ckpt")
    common = ["--shards", str(base / "shards"), "--out", str(base / "cache"), "--workers", "1"]
    for split in ("train", "val"):
        assert main(["cache-queries", "--variant", "50_60", "--split", split,
                     "--base-ckpt", str(ckpts["base"]), *common]) == 0
    assert main(["cache-queries", "--variant", "40_70", "--split", "test",
                 "--base-ckpt", str(ckpts["base40"]), *common]) == 0
    assert main(["train-agg", "--variant", "50_60", "--agg", "add", "--cache",
                 str(base / "cache"), "--base-ckpt", str(ckpts["base"]), "--out",
                 str(base / "agg"), "--epochs", "1", "--accelerator", "cpu",
                 "--devices", "1"]) == 0
    return base, ckpts


def eval_args(base, ckpt, *extra) -> list[str]:
    return ["eval-val", "--variant", "50_60", "--cache", str(base / "cache"), "--shards",
            str(base / "shards"), "--base-ckpt", str(ckpt), "--out", str(base / "reports"),
            "--n-resamples", "200", *extra]


def test_eval_val_writes_every_row(world):
    base, ckpts = world
    assert main(eval_args(base, ckpts["base"], "--agg-ckpts", str(base / "agg" / "agg.ckpt"),
                          "--num-figures", "2")) == 0
    report = json.loads((base / "reports" / "50_60-val.json").read_text())
    assert {"single_frame", "top_k", "nms", "kmeans", "weighted_kmeans", "learned_add"} \
        == set(report["methods"])
    assert report["num_scenarios_scored"] == 4
    assert (base / "reports" / "50_60-val.md").read_text().count("learned_add") >= 1
    assert (base / "reports" / "figures" / "50_60-bars.png").stat().st_size > 0


def test_eval_val_measures_consistency_from_the_cache_one_step_back(world):
    """``--previous-cache``: each row's t-1 prediction from a ``50_60-lag1`` cache; the
    single-frame row's equals the one from the standard cache's own frames t-1 and t."""
    base, ckpts = world
    assert main(["cache-queries", "--variant", "50_60-lag1", "--split", "val", "--base-ckpt",
                 str(ckpts["base"]), "--shards", str(base / "shards"), "--out",
                 str(base / "cache"), "--workers", "1"]) == 0
    assert main(eval_args(base, ckpts["base"], "--agg-ckpts", str(base / "agg" / "agg.ckpt"),
                          "--previous-cache", str(base / "cache"), "--num-figures", "0",
                          "--name", "consistency")) == 0
    diag = json.loads((base / "reports" / "consistency.json").read_text())["diagnostics"]
    across = diag["consistency_m"]["across_caches"]
    assert set(across) == {"single_frame", "learned_add"}
    # float16 embeddings, float32 trajectories: the two routes agree to the millimetre.
    assert across["single_frame"] == pytest.approx(diag["consistency_m"]["single_frame"],
                                                   abs=1e-3)
    assert across["learned_add"] > 0
    assert "Consistency between t-1 and t" in (base / "reports" / "consistency.md").read_text()
    # A lagged cache of another base is refused like any other cache.
    with pytest.raises(CacheMismatchError, match="base_sha256"):
        main(eval_args(base, ckpts["other"], "--previous-cache", str(base / "cache")))


def test_eval_val_names_each_selection_split_by_its_shards(world):
    """The decoder was chosen on this world's val: train-agg recorded val's shards, so the
    report flags it. A decoder from before that record is named through the very cache it
    was selected on, and not at all when that cache is not there."""
    from model.aggregation.checkpoint import load_aggregation
    from pipeline.evaluate.command import selection_shards
    base, ckpts = world
    agg = base / "agg" / "agg.ckpt"
    assert main(eval_args(base, ckpts["base"], "--agg-ckpts", str(agg), "--num-figures", "0",
                          "--name", "selection")) == 0
    val = json.loads((base / "shards" / "val" / "manifest.json").read_text())["fingerprint"]
    selection = json.loads((base / "reports" / "selection.json").read_text())["selection"]
    # Real AV2 fixtures: no synthetic world, so no seed; the base has no training record.
    assert selection == {"scored": {"split": "val", "shard_fingerprint": val, "world_seed": None},
                         "base": None,
                         "decoders": {"learned_add": {"split": "val", "shard_fingerprint": val,
                                                      "world_seed": None}}}
    assert "chosen on the scored split itself" in (base / "reports" / "selection.md").read_text()
    _, card = load_aggregation(agg)
    older = dataclasses.replace(card, select_shard_fingerprint=None)
    assert selection_shards(older, base / "cache", V50_60) == val
    assert selection_shards(older, base / "elsewhere", V50_60) is None
    assert selection_shards(dataclasses.replace(older, val_cache_fingerprint="0" * 64),
                            base / "cache", V50_60) is None


def test_eval_refuses_a_cache_of_another_base(world):
    base, ckpts = world
    with pytest.raises(CacheMismatchError, match="base_sha256"):
        main(eval_args(base, ckpts["other"]))


def test_eval_refuses_a_split_without_ground_truth(world):
    base, ckpts = world
    with pytest.raises(EvaluationError, match="no ground truth"):
        main(["eval-val", "--variant", "40_70", "--split", "test", "--cache",
              str(base / "cache"), "--shards", str(base / "shards"), "--base-ckpt",
              str(ckpts["base40"]), "--out", str(base / "reports")])


def test_submit_writes_a_valid_av2_submission(world):
    base, ckpts = world
    info, state = read_base_decoder(ckpts["base40"])
    decoder = AggregationDecoder(info.config, "add", V40_70.horizon_slice(V40_70.latest_step))
    init_from_base(decoder, state)
    agg = save_aggregation(decoder, base / "agg40.ckpt", {
        "variant": "40_70", "base_sha256": sha256_file(ckpts["base40"]),
        "cache_fingerprint": "untrained", "val_cache_fingerprint": "untrained"})
    out = base / "submission.parquet"
    assert main(["submit", "--cache", str(base / "cache"), "--shards", str(base / "shards"),
                 "--base-ckpt", str(ckpts["base40"]), "--agg-ckpt", str(agg),
                 "--out", str(out)]) == 0
    predictions = ChallengeSubmission.from_parquet(out).predictions
    assert len(predictions) == 4
    for probs, tracks in predictions.values():
        [traj] = tracks.values()
        assert traj.shape == (6, 60, 2) and abs(probs.sum() - 1) < 1e-6
    with pytest.raises(EvaluationError, match="40_70"):
        main(["submit", "--variant", "50_60", "--base-ckpt", str(ckpts["base"]),
              "--agg-ckpt", str(agg)])

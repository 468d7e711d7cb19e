"""``eval-study`` on an mmTrans base (study AV1): arms by aggregation, sharing the ``add``
controls, scored with argoverse-api's metrics."""

from __future__ import annotations

import json

import numpy as np
import pytest

from model.errors import InputError
from model.variant import VAV1
from pipeline.cache.reader import QueryCache
from pipeline.cli import main
from pipeline.evaluate.av1_metrics import av1_sequence_metrics
from pipeline.evaluate.baselines import softmax
from pipeline.study.command import StudySpec, evaluate_study


@pytest.fixture(scope="module")
def decoders(mmtrans_base, mmtrans_caches, tmp_path_factory):
    """add and mean, seeds 1 and 2, and the add control of each seed: (name -> agg.ckpt)."""
    _, ckpt, _ = mmtrans_base
    out = tmp_path_factory.mktemp("av1-study")
    paths = {}
    for agg, extra in (("add", ()), ("mean", ()), ("add-latest", ("--input", "latest"))):
        for seed in (1, 2):
            name = f"{agg}-s{seed}"
            assert main(["train-agg", "--variant", VAV1.name, "--cache", str(mmtrans_caches),
                         "--base-ckpt", str(ckpt), "--out", str(out / name), "--epochs", "1",
                         "--batch-size", "2", "--seed", str(seed), "--agg", agg.split("-")[0],
                         "--accelerator", "cpu", "--devices", "1", *extra]) == 0
            paths[name] = out / name / "agg.ckpt"
    return paths


def test_eval_study_pairs_add_and_mean_with_the_add_controls(mmtrans_base, mmtrans_caches,
                                                             decoders, tmp_path):
    shards, ckpt, _ = mmtrans_base
    spec = StudySpec(ckpt, tuple(decoders.values()), mmtrans_caches, shards,
                     variant=VAV1.name, frames=(1, 2), out=tmp_path, n_resamples=50,
                     agents_out=tmp_path / "agents.npz")
    summary = json.loads(evaluate_study(spec).read_text())
    arms = summary["scored"]["arms"]
    assert set(arms) == {"add", "mean"}
    for arm in arms.values():
        assert arm["seeds"] == [1, 2] and set(arm["frames"]) == {"1", "2", "5"}
        assert arm["b"]["difference"] == pytest.approx(
            arm["tempens"]["minFDE6"] - arm["control"]["minFDE6"])
    # Both arms are compared with the same controls.
    assert arms["add"]["control"] == arms["mean"]["control"]
    assert {d["control"] for d in arms["mean"]["decoders"].values()} == {
        str(decoders["add-latest-s1"]), str(decoders["add-latest-s2"])}
    # single_frame is argoverse-api's minFDE6 of the cached latest frame.
    cache = QueryCache(mmtrans_caches / VAV1.name / "val.zarr")
    batch = cache.read(np.arange(len(cache)))
    expected = av1_sequence_metrics(batch.traj[:, -1].numpy(), softmax(batch.pi[:, -1].numpy()),
                                    batch.gt.numpy(), 6, VAV1.eval_steps)
    assert summary["scored"]["single_frame"]["minFDE6"] == pytest.approx(
        float(np.mean(expected["minFDE"])), rel=1e-6)


def test_eval_study_refuses_an_av1_arm_without_its_add_control(mmtrans_base, mmtrans_caches,
                                                              decoders, tmp_path):
    shards, ckpt, _ = mmtrans_base
    spec = StudySpec(ckpt, (decoders["mean-s1"],), mmtrans_caches, shards, variant=VAV1.name,
                     frames=(1,), out=tmp_path)
    with pytest.raises(InputError, match="no latest-only control of add with seed 1"):
        evaluate_study(spec)
    with pytest.raises(InputError, match="each must be in 1..5"):
        evaluate_study(StudySpec(ckpt, tuple(decoders.values()), mmtrans_caches, shards,
                                 variant=VAV1.name, frames=(10,), out=tmp_path))

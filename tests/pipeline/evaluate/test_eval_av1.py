"""``tempens eval-val`` on AV1 with an mmTransformer base: Table VIII's rows, AV1's metrics."""

from __future__ import annotations

import json

import numpy as np
import pytest

from model.variant import VAV1
from pipeline.cache.reader import QueryCache
from pipeline.cache.store import CacheMismatchError
from pipeline.cli import main
from pipeline.evaluate.av1_metrics import av1_sequence_metrics
from pipeline.evaluate.baselines import softmax


@pytest.fixture(scope="module")
def decoders(mmtrans_base, mmtrans_caches, tmp_path_factory):
    _, ckpt, _ = mmtrans_base
    out = tmp_path_factory.mktemp("av1-decoders")
    paths = []
    for name, extra in (("add", ()), ("latest", ("--input", "latest"))):
        assert main(["train-agg", "--variant", VAV1.name, "--cache", str(mmtrans_caches),
                     "--base-ckpt", str(ckpt), "--out", str(out / name), "--epochs", "1",
                     "--batch-size", "2", "--accelerator", "cpu", "--devices", "1",
                     *extra]) == 0
        paths.append(out / name / "agg.ckpt")
    return paths


def eval_args(mmtrans_base, mmtrans_caches, out, decoders):
    shards, ckpt, _ = mmtrans_base
    return ["eval-val", "--variant", VAV1.name, "--cache", str(mmtrans_caches), "--shards",
            str(shards), "--base-ckpt", str(ckpt), "--out", str(out), "--n-resamples", "50",
            "--num-figures", "1", "--agg-ckpts", *map(str, decoders)]


def test_eval_val_reports_table_viii_rows_with_av1_metrics(mmtrans_base, mmtrans_caches,
                                                           decoders, tmp_path):
    assert main(eval_args(mmtrans_base, mmtrans_caches, tmp_path, decoders)) == 0
    report = json.loads((tmp_path / f"{VAV1.name}-val.json").read_text())
    methods = report["methods"]
    assert {"single_frame", "learned_add", "latest_only_learned_add"} <= set(methods)
    assert report["variant"]["dataset"] == "av1" and "argoverse-api" in report["conventions"][0]
    assert report["tables"]["main"]["paper"]["table"] == "VIII"
    assert "learned_add" in report["contrasts"]
    # The single-frame row is AV1's metrics on the cached latest frame.
    batch = QueryCache(mmtrans_caches / VAV1.name / "val.zarr").read([0, 1, 2])
    expected = av1_sequence_metrics(batch.traj[:, -1].numpy(),
                                    softmax(batch.pi[:, -1].numpy()), batch.gt.numpy(), 6,
                                    VAV1.eval_steps)
    means = methods["single_frame"]["means"]
    assert means["minFDE6"] == pytest.approx(float(np.mean(expected["minFDE"])), rel=1e-6)
    assert means["MR6"] == pytest.approx(float(np.mean(expected["MR"])), rel=1e-6)
    md = (tmp_path / f"{VAV1.name}-val.md").read_text()
    assert "## Main comparison (like the paper's Table VIII)" in md
    assert "the 4 earlier frames add" in md


def test_eval_val_refuses_a_qcnet_base_for_the_mmtrans_cache(mmtrans_base, mmtrans_caches,
                                                             decoders, tmp_path):
    from model.qcnet.checkpoint import save_base
    from model.qcnet.config import QCNetConfig
    from model.qcnet.network import QCNet

    qcnet = save_base(QCNet(QCNetConfig.for_variant(VAV1)), tmp_path / "qcnet.ckpt")
    args = eval_args(mmtrans_base, mmtrans_caches, tmp_path, decoders)
    args[args.index("--base-ckpt") + 1] = str(qcnet)
    with pytest.raises(CacheMismatchError, match="built from other inputs: base_sha256"):
        main(args)

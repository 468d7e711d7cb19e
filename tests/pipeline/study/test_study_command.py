"""``eval-study`` and train-agg's v3 options end to end on the real fixtures, tiny base."""

from __future__ import annotations

import json
import re

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from av2_testing import replicate_fixtures, tiny_base_config

from model.aggregation.checkpoint import (
    init_from_base,
    load_aggregation,
    read_base_decoder,
    save_aggregation,
)
from model.aggregation.decoder import AggregationDecoder
from model.checkpoint import sha256_file
from model.errors import InputError
from model.qcnet.checkpoint import save_base
from model.qcnet.network import QCNet
from model.variant import V50_60
from pipeline.cache.reader import QueryCache, expected_provenance
from pipeline.cache.store import cache_path
from pipeline.cli import main
from pipeline.cluster import ClusterSpec
from pipeline.study.command import (
    PART_SIZE,
    StudySpec,
    evaluate_study,
    limit_frames,
    load_arms,
    load_part,
    parts_folder,
    save_part,
    score,
)
from pipeline.train.quiet import BENIGN


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("study")
    av2 = root / "av2"
    replicate_fixtures(av2 / "train", 1, tag="train")
    replicate_fixtures(av2 / "val", 2, tag="val")
    assert main(["shards", "--root", str(av2), "--out", str(root / "shards"),
                 "--select-fraction", "0.25", "--workers", "1"]) == 0
    torch.manual_seed(0)
    ckpt = save_base(QCNet(tiny_base_config(V50_60)), root / "base.ckpt")
    for split in ("train", "select", "val"):
        assert main(["cache-queries", "--variant", "50_60", "--split", split, "--base-ckpt",
                     str(ckpt), "--shards", str(root / "shards"), "--out", str(root / "cache"),
                     "--agents", "scored", "--workers", "1"]) == 0
    return root, ckpt


def untrained(root, ckpt, name: str, seed: int, inject: str = "refine", input: str = "temporal",
              dropout: float = 0.0, perturb: float = 0.0):
    """A decoder record as train-agg writes it, initialised from the base (and moved by
    ``perturb`` so that arms differ)."""
    info, state = read_base_decoder(ckpt)
    decoder = AggregationDecoder(info.config, "add", V50_60.horizon_slice(V50_60.latest_step),
                                 inject=inject, frame_dropout=dropout)
    init_from_base(decoder, state)
    torch.manual_seed(seed)
    with torch.no_grad():
        for p in decoder.to_loc_refine_pos.parameters():
            p.add_(perturb * torch.randn_like(p))
    return save_aggregation(decoder, root / "decoders" / f"{name}.ckpt", {
        "variant": "50_60", "base_sha256": sha256_file(ckpt), "cache_fingerprint": "untrained",
        "val_cache_fingerprint": "untrained", "input": input, "seed": seed})


def arms(root, ckpt):
    return [untrained(root, ckpt, f"refine-s{s}", s, perturb=0.01) for s in (1, 2)] + \
        [untrained(root, ckpt, f"refine-latest-s{s}", s, input="latest") for s in (1, 2)] + \
        [untrained(root, ckpt, "propose-s1", 1, inject="propose", perturb=0.02),
         untrained(root, ckpt, "propose-latest-s1", 1, inject="propose", input="latest"),
         untrained(root, ckpt, "refine-dropout-s1", 1, dropout=0.5, perturb=0.03)]


def test_train_agg_records_the_injection_dropout_and_selection(world, tmp_path, capsys):
    root, ckpt = world
    out = tmp_path / "propose"
    assert main(["train-agg", "--variant", "50_60", "--cache", str(root / "cache"),
                 "--base-ckpt", str(ckpt), "--out", str(out), "--epochs", "1",
                 "--inject", "propose", "--frame-dropout", "0.5", "--select-agents", "cached",
                 "--seed", "5", "--accelerator", "cpu", "--devices", "1"]) == 0
    err = capsys.readouterr().err
    assert "warning" not in err
    # A tiny training prints its summary line and none of the known-benign warnings.
    assert not [pattern for pattern, _ in BENIGN if re.search(pattern, err)]
    decoder, card = load_aggregation(out / "agg.ckpt", expect_base_sha=sha256_file(ckpt))
    assert (card.inject, card.frame_dropout, card.seed) == ("propose", 0.5, 5)
    assert card.select_split == "select"  # the default, since the cache has select
    assert card.select_agents == "cached"
    assert card.select_shard_fingerprint is not None
    assert decoder.inject == "propose" and decoder.frame_dropout == 0.5
    # The projection trained away from its zero start.
    assert decoder.agg_propose_proj.weight.abs().sum() > 0


@pytest.mark.parametrize("extra,match", [
    (["--frame-dropout", "0.5", "--input", "latest"], "needs earlier frames"),
    (["--frame-dropout", "1.5"], "must be in"),
])
def test_train_agg_refuses_bad_dropout(world, tmp_path, extra, match):
    root, ckpt = world
    with pytest.raises(InputError, match=match):
        main(["train-agg", "--variant", "50_60", "--cache", str(root / "cache"), "--base-ckpt",
              str(ckpt), "--out", str(tmp_path / "x"), *extra])
    assert not (tmp_path / "x").exists()


def test_eval_study_scores_every_arm_seed_and_frame_count(world):
    root, ckpt = world
    decoders = arms(root, ckpt)
    spec = StudySpec(ckpt, tuple(decoders), root / "cache", root / "shards", frames=(1, 5),
                     out=root / "reports", agents_out=root / "agents.npz", n_resamples=100)
    summary = json.loads(evaluate_study(spec).read_text())
    scored, focal = summary["scored"], summary["focal"]
    assert set(scored["arms"]) == {"refine", "propose", "refine+dropout"}
    assert scored["agents"] > focal["agents"] == focal["scenarios"] == scored["scenarios"]
    refine = scored["arms"]["refine"]
    assert refine["seeds"] == [1, 2] and refine["b"]["seeds"] == 2
    assert set(refine["frames"]) == {"1", "5", "10"}
    assert refine["frames"]["10"]["vs_all_frames"]["difference"] == 0.0
    # (b) is the TempEns mean minus the control mean, over the same agents and seeds.
    assert refine["b"]["difference"] == pytest.approx(
        refine["tempens"]["minFDE6"] - refine["control"]["minFDE6"])
    assert scored["arms"]["refine+dropout"]["b"]["seeds"] == 1
    assert summary["choice"] in ("refine", "propose")
    agents = np.load(root / "agents.npz")
    assert len(agents["scenario_id"]) == scored["agents"]
    assert "refine/tempens/s1@1:minFDE6" in agents.files
    md = (root / "reports" / "study-50_60-val.md").read_text()
    assert "Focal agents only" in md and "m=1" in md and "`refine+dropout`" in md


def test_a_control_fed_m_frames_is_the_latest_only_row(world):
    """m = 1 of a TempEns decoder reads exactly what its control reads."""
    mask = torch.ones(3, 10, dtype=torch.bool)
    assert limit_frames(mask, 1).sum(dim=1).tolist() == [1, 1, 1]
    assert limit_frames(mask, 1)[:, -1].all()
    assert torch.equal(limit_frames(mask, 10), mask)


def test_eval_study_refuses_an_arm_without_its_control(world, tmp_path):
    root, ckpt = world
    decoders = arms(root, ckpt)
    spec = StudySpec(ckpt, (decoders[0],), root / "cache", root / "shards", out=tmp_path)
    with pytest.raises(InputError, match="no latest-only control of refine with seed 1"):
        evaluate_study(spec)
    twice = StudySpec(ckpt, (decoders[0], decoders[0]), root / "cache", root / "shards",
                      out=tmp_path)
    with pytest.raises(InputError, match="a second tempens of arm refine"):
        evaluate_study(twice)
    with pytest.raises(InputError, match="--frames"):
        evaluate_study(StudySpec(ckpt, tuple(decoders), root / "cache", root / "shards",
                                 frames=(0,), out=tmp_path))
    assert not any(tmp_path.iterdir())


def test_train_agg_without_a_select_cache_chooses_on_val_and_says_so(world, tmp_path, capsys):
    root, ckpt = world
    cache = tmp_path / "cache" / "50_60"
    cache.mkdir(parents=True)
    for split in ("train", "val"):  # the same caches, without select's
        (cache / f"{split}.zarr").symlink_to(root / "cache" / "50_60" / f"{split}.zarr")
    out = tmp_path / "agg"
    assert main(["train-agg", "--variant", "50_60", "--cache", str(tmp_path / "cache"),
                 "--base-ckpt", str(ckpt), "--out", str(out), "--epochs", "1",
                 "--accelerator", "cpu", "--devices", "1"]) == 0
    [line] = [x for x in capsys.readouterr().err.splitlines() if "warning" in x]
    assert line.startswith("tempens train-agg: warning: no 'select' split")
    assert load_aggregation(out / "agg.ckpt")[1].select_split == "val"



def test_eval_study_resumes_from_the_parts_a_stopped_run_kept(world):
    """Parts already scored are read back, not scored again, and only under the key of
    what they were scored with; the finished report removes its own."""
    root, ckpt = world
    spec = StudySpec(ckpt, tuple(arms(root, ckpt)[:4]), root / "cache", root / "shards",
                     frames=(1,), out=root / "resumed", n_resamples=50)
    cache = QueryCache(cache_path(root / "cache", V50_60, "val"),
                       expected_provenance(ckpt, root / "shards", "val", V50_60))
    decoders = load_arms(spec, sha256_file(ckpt), "qcnet")
    frames, one = (1, 10), ClusterSpec(workers=1)
    folder = parts_folder(cache, decoders, frames, 256, "cpu", 8)
    assert folder != parts_folder(cache, decoders, (2, 10), 256, "cpu", 8)
    assert folder != parts_folder(cache, decoders[:2], frames, 256, "cpu", 8)
    first = score(cache, decoders, frames, 256, "cpu", one, part_size=8, parts=folder)
    kept = sorted(folder.glob("part-*.npz"))
    assert len(kept) == -(-len(cache) // 8) >= 2
    kept[0].unlink()  # a run stopped before its first part finished
    again = score(cache, decoders, frames, 256, "cpu", one, part_size=8, parts=folder)
    for row, cols in first.items():
        for metric, values in cols.items():
            assert np.array_equal(again[row][metric], values), (row, metric)
    marked = load_part(kept[1])  # a value no decoder gives: read back, so not rescored
    marked["single_frame"]["minFDE6"][:] = -1.0
    save_part(kept[1], marked)
    reread = score(cache, decoders, frames, 256, "cpu", one, part_size=8, parts=folder)
    assert (reread["single_frame"]["minFDE6"] == -1.0).sum() == len(
        marked["single_frame"]["minFDE6"])
    own = parts_folder(cache, decoders, frames, 256, "cpu", PART_SIZE)
    evaluate_study(spec)
    assert not own.exists() and folder.exists()


def test_eval_study_splits_its_endpoints_by_intent(world, tmp_path):
    """The changed and unchanged blocks partition the scored agents (issue 43's split)."""
    root, ckpt = world
    first = V50_60.frame_steps[0]
    scenario = sorted(p.name for p in (root / "av2" / "val").iterdir())[0]
    table = next((root / "av2" / "val" / scenario).glob("scenario_*.parquet"))
    tracks = pq.read_table(table, columns=["track_id", "object_category"]).to_pydict()
    scored = sorted({t for t, c in zip(tracks["track_id"], tracks["object_category"],
                                       strict=True) if c >= 2})
    behaviour = table.parent / f"behaviour_{scenario}.json"
    behaviour.write_text(json.dumps({scored[0]: {"stop": [first + 1, first + 20]},
                                     scored[1]: {"late_decision": [first + 4]},
                                     scored[2]: {"stop": [first - 30, first - 2]}}))
    try:
        spec = StudySpec(ckpt, tuple(arms(root, ckpt)[:4]), root / "cache", root / "shards",
                         frames=(1,), out=tmp_path, n_resamples=20, world=root / "av2")
        summary = json.loads(evaluate_study(spec).read_text())
    finally:
        behaviour.unlink()
    split = summary["intent"]
    assert split["changed_agents"] == 2  # the third stopped before the frames
    assert split["changed"]["agents"] + split["unchanged"]["agents"] == summary["scored"][
        "agents"]
    assert np.isclose(split["rates"]["changed"], 2 / summary["scored"]["agents"])
    assert np.isclose(split["rates"]["stop"], 2 / summary["scored"]["agents"])
    assert "### Intent changed within the frames" in (tmp_path / "study-50_60-val.md").read_text()
    with pytest.raises(InputError, match="no behaviour_<id>.json"):
        evaluate_study(spec)

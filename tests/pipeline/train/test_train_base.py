"""Base training end to end on shards of the real fixtures: fit, checkpoint, resume, NaN."""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import lightning as L
import pytest
import torch
from av2_testing import train_val_shards

from model.checkpoint import CheckpointError
from model.qcnet.checkpoint import load_base
from model.qcnet.config import QCNetConfig
from model.variant import TOTAL_STEPS, V50_60, VAV1
from pipeline.cli import main
from pipeline.train import command
from pipeline.train.data import WindowDataModule, training_frames
from pipeline.train.module import BaseModule, parameter_groups, run_outputs, warmup_cosine


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    base = tmp_path_factory.mktemp("train")
    return train_val_shards(base)


def train_args(shards, out, **over) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    args = parser.parse_args(["--shards", str(shards), "--out", str(out), "--epochs", "1",
                              "--max-train-windows", "8", "--batch-size", "4",
                              "--accelerator", "cpu", "--devices", "1"])
    for key, value in over.items():
        setattr(args, key, value)
    return args


def test_fit_writes_a_reference_layout_checkpoint(shards, tmp_path, capsys):
    out = tmp_path / "run"
    assert command.run(train_args(shards, out)) == 0
    model = load_base(out / "base.ckpt", expected=QCNetConfig.for_variant(V50_60, "small"))
    assert not model.training
    assert (out / "checkpoints" / "last.ckpt").is_file()
    assert "constant velocity" in capsys.readouterr().out
    # Each epoch's mode-coverage diagnostics and the collapse rule's verdict are kept.
    summary = json.loads((out / "metrics.json").read_text())
    (epoch,) = summary["per_epoch"]
    assert {"val_minFDE", "val_minFDE1", "val_spread", "val_effective_modes",
            "val_fde6_over_fde1", "val_collapsed"} <= set(epoch)
    shares = [epoch[f"val_win_share_{k}"] for k in range(6)]
    assert sum(shares) == pytest.approx(1.0)
    assert epoch["val_minFDE"] <= epoch["val_minFDE1"]
    assert summary["recipe"]["train_agents"] == "scored" and summary["recipe"]["seed"] == 2023
    # The Lightning checkpoint itself carries the reference's key names.
    lightning_ckpt = torch.load(out / "checkpoints" / "last.ckpt", weights_only=False)
    assert set(lightning_ckpt["state_dict"]) == set(model.state_dict())
    # Resuming for one more epoch loads the optimiser state onto the right parameters.
    assert command.run(train_args(shards, out, resume=True, epochs=2)) == 0

    # A committed copy of the run (last.ckpt and the CSV logs) continues in a folder of its
    # own (a bare machine): the run picks up at epoch 2 and keeps the curve of epochs 0-1.
    committed = tmp_path / "committed"
    copied = committed / "checkpoints" / "last.ckpt"
    for path in [out / "checkpoints" / "last.ckpt", *out.glob("logs/version_*/metrics.csv")]:
        (committed / path.relative_to(out)).parent.mkdir(parents=True, exist_ok=True)
        (committed / path.relative_to(out)).write_bytes(path.read_bytes())
    again = tmp_path / "elsewhere"
    assert command.run(train_args(shards, again, resume_from=copied, epochs=3)) == 0
    epochs = [e["epoch"] for e in json.loads((again / "metrics.json").read_text())["per_epoch"]]
    assert epochs == [0, 1, 2]
    load_base(again / "base.ckpt", expected=QCNetConfig.for_variant(V50_60, "small"))
    # A committed state with no epoch left to run still leaves its last.ckpt in the new run
    # folder, for a longer schedule to continue from.
    done = tmp_path / "done"
    assert command.run(train_args(shards, done, resume_from=copied, epochs=2)) == 0
    assert (done / "checkpoints" / "last.ckpt").read_bytes() == copied.read_bytes()

    # Weights alone, or another model, cannot be resumed: one line each, before training.
    with pytest.raises(CheckpointError, match="not a training checkpoint.*optimizer_states"):
        command.run(train_args(shards, tmp_path / "w", resume_from=out / "base.ckpt"))
    with pytest.raises(CheckpointError, match="differs from this run's in hidden_dim"):
        command.run(train_args(shards, tmp_path / "m", resume_from=copied,
                               set=["hidden_dim=32"]))


def test_training_windows_cover_standard_and_streaming_frames(shards):
    data = WindowDataModule(shards, V50_60, batch_size=2)
    data.setup()
    assert {c for _, c in data.train_set.index} == set(training_frames(V50_60))
    assert {c for _, c in data.val_set.index} == {V50_60.latest_step}


def test_parameter_groups_follow_the_reference_rules():
    module = BaseModule(QCNetConfig.for_variant(V50_60, "small").to_hparams())
    decay, no_decay = parameter_groups(module.net, 1e-4)
    assert decay["weight_decay"] == 1e-4 and no_decay["weight_decay"] == 0.0
    names = {id(p): n for n, p in module.net.named_parameters()}
    decay_names = {names[id(p)] for p in decay["params"]}
    assert "decoder.traj_emb.weight_ih_l0" in decay_names
    assert "decoder.to_pi.mlp.0.weight" in decay_names
    assert not any(n.endswith("bias") or "emb.weight" in n or "norm" in n
                   for n in decay_names if "traj_emb.weight" not in n)
    total = len(decay["params"]) + len(no_decay["params"])
    assert total == len(list(module.net.parameters()))


def test_nan_loss_names_the_scenarios(shards, monkeypatch):
    data = WindowDataModule(shards, V50_60, batch_size=2)
    data.setup()
    batch = next(iter(data.train_dataloader()))
    module = BaseModule(QCNetConfig.for_variant(V50_60, "small").to_hparams())
    monkeypatch.setattr("pipeline.train.module.qcnet_loss",
                        lambda *a: {"total": torch.tensor(float("nan"))})
    with pytest.raises(FloatingPointError, match=batch["scenario_id"][0]):
        module.training_step(batch, 0)


def test_two_process_ddp_on_cpu(shards, tmp_path):
    """``--devices 2``: Lightning's DDP launcher re-runs the command for rank 1 (so this runs
    the console script, not pytest); the ranks split each epoch's windows and agree on the
    monitored metric, so one set of checkpoints and one base come out."""
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [str(Path(sys.executable).with_name("tempens")), "train-base", "--shards", str(shards),
         "--out", str(out), "--epochs", "1", "--max-train-windows", "8", "--batch-size", "2",
         "--accelerator", "cpu", "--devices", "2"],
        env=env, capture_output=True, text=True, timeout=600)
    log = done.stdout + done.stderr
    assert done.returncode == 0, log[-3000:]
    assert "MEMBER: 2/2" in log and "Traceback" not in log
    load_base(out / "base.ckpt", expected=QCNetConfig.for_variant(V50_60, "small"))
    ranked = sorted(p.name for p in (out / "checkpoints").glob("epoch=*.ckpt"))
    assert len(ranked) == 1, ranked
    with (out / "logs" / "version_0" / "metrics.csv").open() as f:
        steps = [int(row["step"]) for row in csv.DictReader(f)]
    assert max(steps) == 1  # 8 windows / 2 ranks / batches of 2: 2 steps (0 and 1)


def test_batches_carry_the_steps_each_agents_scenario_has_left(shards):
    data = WindowDataModule(shards, V50_60, batch_size=3)
    data.setup()
    batch = next(iter(data.train_dataloader()))
    per_agent = batch["agent__steps_left"]
    assert per_agent.shape == batch["agent__batch"].shape
    assert batch["total_steps"] == [TOTAL_STEPS] * 3
    expected = TOTAL_STEPS - 1 - torch.tensor(batch["current_step"])[batch["agent__batch"]]
    assert torch.equal(per_agent, expected)


def test_scored_training_predicts_only_scored_and_focal_agents(shards):
    data = WindowDataModule(shards, V50_60, batch_size=2)
    data.setup()
    batch = next(iter(data.train_dataloader()))
    hparams = QCNetConfig.for_variant(V50_60, "small").to_hparams()
    module = BaseModule(hparams, train_agents="scored").eval()
    scored = module.trained_agents(batch)
    assert BaseModule(hparams).trained_agents(batch) is batch  # the reference: every agent
    category = batch["agent__category"]
    predicted = scored["agent__predict_mask"].any(-1)
    assert predicted.any() and not predicted[category < 2].any()
    keep = category >= 2
    assert torch.equal(scored["agent__predict_mask"][keep], batch["agent__predict_mask"][keep])
    assert batch["agent__predict_mask"][~keep].any()  # the fixtures have others to drop
    # The loss then covers only those agents: changing another agent's future changes nothing.
    other = (~keep & batch["agent__predict_mask"].any(-1)).nonzero()[0, 0]
    moved = {**batch, "agent__position": batch["agent__position"].clone()}
    moved["agent__position"][other, V50_60.num_historical_steps:] += 5.0
    with torch.no_grad():
        first = module.training_step(batch, 0)
        second = module.training_step(moved, 0)
    assert torch.equal(first, second)
    with pytest.raises(ValueError, match="train_agents"):
        BaseModule(hparams, train_agents="focal")


def test_set_changes_the_trained_configuration():
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    args = parser.parse_args(["--set", "pl2a_radius=35", "--set", "num_freq_bands=12"])
    spec = command.TrainBaseSpec.from_args(args)
    assert spec.overrides == ("pl2a_radius=35", "num_freq_bands=12")
    config = QCNetConfig.from_hparams(command.hparams_for(spec))
    small = QCNetConfig.for_variant(V50_60, "small")
    assert config.differences(small) == ["num_freq_bands", "pl2a_radius"]
    with pytest.raises(ValueError, match="cannot set"):
        command.hparams_for(command.TrainBaseSpec(Path("s"), overrides=("num_modes=3",)))


def test_warmup_rises_linearly_then_follows_a_cosine_to_zero():
    factor = warmup_cosine(total_steps=10, warmup_steps=2)
    assert [factor(i) for i in range(3)] == [0.5, 1.0, 1.0]
    assert factor(6) == pytest.approx(0.5)  # half way through the 8 decay steps
    assert factor(10) == pytest.approx(0.0)
    with pytest.raises(ValueError, match="warmup must be a share of the steps"):
        BaseModule(QCNetConfig.for_variant(V50_60, "small").to_hparams(), warmup=1.5)


def test_warmup_clipping_and_all_agents_are_the_recorded_recipe(shards, tmp_path):
    out = tmp_path / "r1"
    args = train_args(shards, out, warmup=0.25, clip=5.0, train_agents="all", open_shards=3)
    assert command.run(args) == 0
    recipe = json.loads((out / "metrics.json").read_text())["recipe"]
    assert (recipe["warmup"], recipe["clip"], recipe["train_agents"],
            recipe["open_shards"]) == (0.25, 5.0, "all", 3)
    # The schedule steps per batch (2 steps: 8 windows in batches of 4), not per epoch.
    state = torch.load(out / "checkpoints" / "last.ckpt", weights_only=False)
    assert state["lr_schedulers"][0]["last_epoch"] == 2


def test_diagnose_base_reproduces_the_runs_own_last_epoch(shards, tmp_path, capsys):
    """diagnose-base on the split train-base validated on gives the figures it logged, for
    the final base and for a kept epoch checkpoint alike."""
    out = tmp_path / "run"
    assert command.run(train_args(shards, out)) == 0
    logged = json.loads((out / "metrics.json").read_text())["per_epoch"][0]
    epoch_ckpt = next((out / "checkpoints").glob("epoch=*.ckpt"))
    report = tmp_path / "diag.json"
    assert main(["diagnose-base", "--base-ckpt", str(out / "base.ckpt"), str(epoch_ckpt),
                 "--shards", str(shards), "--split", "val", "--out", str(report)]) == 0
    bases = json.loads(report.read_text())["bases"]
    for figures in bases.values():
        for name in ("minFDE", "minFDE1", "spread", "win_share_0", "effective_modes"):
            assert figures[name] == pytest.approx(logged[f"val_{name}"], rel=1e-4), name
        assert figures["collapsed"] == bool(logged["val_collapsed"])
    assert "diagnose-base:" in capsys.readouterr().out


def test_diagnose_base_judges_the_seeds_of_a_recipe(shards, tmp_path, capsys):
    runs = []
    for seed in (1, 2):
        out = tmp_path / f"s{seed}"
        assert command.run(train_args(shards, out, seed=seed)) == 0
        runs.append(out)
    report = tmp_path / "seeds.json"
    assert main(["diagnose-base", "--runs", *map(str, runs), "--shards", str(shards),
                 "--split", "val", "--out", str(report)]) == 0
    got = json.loads(report.read_text())
    scores = [got["bases"][str(r / "base.ckpt")]["minFDE"] for r in runs]
    assert got["seeds"]["minFDE6_spread"] == pytest.approx(max(scores) / min(scores) - 1)
    flagged = sum(got["bases"][str(r / "base.ckpt")]["collapsed"] for r in runs)
    assert got["seeds"]["flagged"] == flagged
    assert got["seeds"]["robust"] == (got["seeds"]["minFDE6_spread"] <= 0.1 and not flagged)
    assert [len(got["runs"][str(r)]["curve"]) for r in runs] == [1, 1]
    assert got["runs"][str(runs[1])]["recipe"]["seed"] == 2
    assert "2 seeds: minFDE6 spread" in capsys.readouterr().out
    with pytest.raises(SystemExit):  # one of --base-ckpt and --runs
        main(["diagnose-base", "--shards", str(shards)])


def test_training_frames_list_each_current_step_once():
    assert training_frames(V50_60) == (49, *range(50, 60))
    # AV1's oldest frame is the standard window (step 19): it is not trained on twice.
    assert training_frames(VAV1) == (19, 20, 21, 22, 23)


class _Worsening(L.LightningModule):
    """A one-weight model whose val_minFDE gets worse every epoch."""

    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))

    def training_step(self, batch, batch_idx):
        return (self.w - batch[0]).pow(2).mean()

    def validation_step(self, batch, batch_idx):
        self.log("val_minFDE", float(self.current_epoch))

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def test_last_checkpoint_follows_every_epoch_not_only_the_top_3(tmp_path):
    data = torch.utils.data.DataLoader(torch.utils.data.TensorDataset(torch.ones(2, 1)))
    _, saving, _ = run_outputs(tmp_path)
    trainer = L.Trainer(max_epochs=5, callbacks=saving, logger=False, enable_progress_bar=False,
                        enable_model_summary=False)
    trainer.fit(_Worsening(), data, data)
    last = torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=False)
    assert last["epoch"] == 4  # the last epoch, though epochs 3 and 4 never entered the top 3
    assert sorted(p.name for p in (tmp_path / "checkpoints").glob("epoch=*")) == [
        "epoch=0-val_minFDE=0.000.ckpt", "epoch=1-val_minFDE=1.000.ckpt",
        "epoch=2-val_minFDE=2.000.ckpt"]


def test_a_resumed_run_trains_the_same_weights_as_one_never_stopped(shards, tmp_path,
                                                                      monkeypatch):
    """With --epoch-seeds randomness (dropout) is drawn per epoch from (seed, epoch): where a
    run was interrupted does not change the weights it ends with."""
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    assert command.run(train_args(shards, straight, epochs=3, epoch_seeds=True)) == 0

    class StopsAfterEpoch0(L.Trainer):  # a machine shut down after epoch 0
        def __init__(self, **kwargs) -> None:
            super().__init__(**{**kwargs, "max_epochs": 1})

    with monkeypatch.context() as patch:
        patch.setattr(command.L, "Trainer", StopsAfterEpoch0)
        assert command.run(train_args(shards, stopped, epochs=3, epoch_seeds=True)) == 0
    assert command.run(train_args(shards, stopped, epochs=3, resume=True, epoch_seeds=True)) == 0
    last = Path("checkpoints") / "last.ckpt"  # base.ckpt is the best epoch's, maybe epoch 0
    a = torch.load(straight / last, weights_only=False)
    b = torch.load(stopped / last, weights_only=False)
    assert a["epoch"] == b["epoch"] == 2
    assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"])
    assert json.loads((stopped / "metrics.json").read_text())["recipe"]["epoch_seeds"]

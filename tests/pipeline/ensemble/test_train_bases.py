"""``train-bases``: member runs planned from one command line, trained as Dask tasks."""

from __future__ import annotations

import argparse

import pytest
from av2_testing import train_val_shards

from model.checkpoint import sha256_file
from model.errors import InputError
from model.qcnet.checkpoint import load_base
from pipeline.cli import main
from pipeline.ensemble import train_bases
from pipeline.ensemble.members import forwarded

# One tiny epoch per member: enough to write a base.ckpt.
TINY = ["--epochs", "1", "--max-train-windows", "4", "--max-val-windows", "2",
        "--batch-size", "2", "--accelerator", "cpu", "--devices", "1"]


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    base = tmp_path_factory.mktemp("bases")
    return train_val_shards(base)


def parsed(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    train_bases.add_arguments(parser)
    return parser.parse_args(list(argv))


def test_members_get_their_own_seed_epochs_and_run_folder(tmp_path):
    args = parsed("--seeds", "7", "--epochs", "2", "3", "--out-root", str(tmp_path), "--",
                  "--variant", "40_70", "--lr", "0.01")
    members = train_bases.member_runs(args)
    assert [(m.seed, m.epochs, m.lr, m.variant) for m in members] == [
        (7, 2, 0.01, "40_70"), (7, 3, 0.01, "40_70")]
    assert [m.out for m in members] == [tmp_path / "base-40_70-small-s7-e2",
                                        tmp_path / "base-40_70-small-s7-e3"]
    # Without per-member epochs, --epochs is a shared option like any other.
    members = train_bases.member_runs(parsed("--seeds", "1", "2", "--", "--epochs", "4"))
    assert [(m.seed, m.epochs, m.out.name) for m in members] == [
        (1, 4, "base-50_60-small-s1"), (2, 4, "base-50_60-small-s2")]


def test_member_options_are_refused_after_the_separator():
    with pytest.raises(InputError, match="--seed is set per member"):
        train_bases.member_runs(parsed("--seeds", "1", "--", "--seed=3"))
    with pytest.raises(InputError, match="--epochs is set per member"):
        train_bases.member_runs(parsed("--seeds", "1", "--epochs", "2", "--", "--epochs", "3"))
    with pytest.raises(InputError, match="one value or one per member"):
        train_bases.member_specs([1, 2, 3], [4, 5])
    with pytest.raises(InputError, match="repeat"):
        train_bases.member_specs([1, 1], None)
    assert forwarded(["--", "--lr", "1"], ("--seed",), "x") == ["--lr", "1"]


def test_trains_two_members_on_the_cluster(shards, scheduler, tmp_path, capsys):
    assert main(["train-bases", "--seeds", "1", "2", "--out-root", str(tmp_path),
                 "--scheduler", scheduler, "--", "--shards", str(shards), *TINY]) == 0
    ckpts = [tmp_path / f"base-50_60-small-s{s}" / "base.ckpt" for s in (1, 2)]
    for ckpt in ckpts:
        assert not load_base(ckpt).training
    assert sha256_file(ckpts[0]) != sha256_file(ckpts[1])  # other seeds, other weights
    assert "2 of 2 members" in capsys.readouterr().out

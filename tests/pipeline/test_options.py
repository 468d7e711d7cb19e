"""The shared options: declared once, with the variant's choices and one data root."""

from __future__ import annotations

import argparse
import importlib
import re
from pathlib import Path

import pytest

from pipeline import options
from pipeline.cli import COMMANDS, leading_options, main

ROOT = Path(__file__).resolve().parents[2]
#: Options that pipeline/options.py declares; nowhere else may declare them again. (The
#: cache benchmark's --shards means "shards to time, default: built from the fixtures";
#: bench-worlds' --shards and diagnose-base's --base-ckpt take several: they keep their own.)
SHARED = ("--variant", "--base-ckpt", "--shards", "--cache", "--device")
OWN = {("pipeline/bench/cache.py", "--shards"), ("pipeline/bench/worlds.py", "--shards"),
       ("pipeline/train/diagnose.py", "--base-ckpt"),
       ("pipeline/bench/agg.py", "--cache")}


def test_shared_options_are_declared_once():
    found = []
    for path in sorted((ROOT / "pipeline").rglob("*.py")):
        rel = str(path.relative_to(ROOT))
        if rel == "pipeline/options.py":
            continue
        for option in re.findall(r"add_argument\(\s*\"(--[a-z-]+)\"", path.read_text()):
            if option in SHARED and (rel, option) not in OWN:
                found.append(f"{rel}: {option}")
    assert not found, found


def test_the_variant_has_choices(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["eval-val", "--variant", "30_80", "--base-ckpt", "x"])
    assert stop.value.code == 2
    assert "invalid choice: '30_80'" in capsys.readouterr().err
    assert options.variant_names() == ["50_60", "40_70", "av1_20_30"]
    # AV1's oldest frame is its first full window: it has no step to spare for a lag.
    assert options.variant_names(lagged=True)[3:] == ["50_60-lag1", "40_70-lag1"]


def test_default_paths_derive_from_one_data_root(tmp_path, monkeypatch):
    """``tempens --data DIR`` (or TEMPENS_DATA): every default path lies under DIR."""
    monkeypatch.delenv(options.DATA_ENV, raising=False)
    assert leading_options(["--data", str(tmp_path), "--debug", "shards", "--x"]) == (
        True, ["shards", "--x"])
    assert options.data_root() == tmp_path  # set in the environment: child processes see it
    expected = {"shards": {"out": "shards"},
                "cache-queries": {"out": "cache", "shards": "shards"},
                "train-base": {"shards": "shards"},
                "eval-val": {"cache": "cache", "shards": "shards"}}
    for name, paths in expected.items():
        parser = argparse.ArgumentParser()
        importlib.import_module(COMMANDS[name][0]).add_arguments(parser)
        defaults = {a.dest: a.default for a in parser._actions}
        assert {k: defaults[k] for k in paths} == {k: tmp_path / v for k, v in paths.items()}
    # synth's output and shards' input depend on their --format: resolved when read.
    assert options.synth_root("av2") == tmp_path / "av2-synth"
    assert options.synth_root("av1") == tmp_path / "av1-synth"


def test_the_makefile_derives_its_paths_from_data():
    makefile = (ROOT / "Makefile").read_text()
    assert "DATA ?= data" in makefile and "export TEMPENS_DATA := $(DATA)" in makefile
    literal = [line for line in makefile.splitlines()
               if re.search(r"(?<![\w$(/])data/", line) and not line.lstrip().startswith("#")]
    assert not literal, literal

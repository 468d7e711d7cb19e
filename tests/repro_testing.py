"""Helpers of the study tests: a tiny profile's study run end to end."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.repro import arms


def run_tiny_study(profile: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                   ) -> tuple[Path, Path, dict]:
    """``tempens repro --profile <profile>`` into ``tmp_path``'s ``work/`` and ``out/``, its
    kept decoders under ``tmp_path/repo``; -> work, out and the stages it recorded."""
    monkeypatch.setattr(arms, "REPO_ROOT", tmp_path / "repo")
    work, out = tmp_path / "work", tmp_path / "out"
    assert main(["repro", "--profile", profile, "--work", str(work), "--out", str(out)]) == 0
    return work, out, json.loads((work / "stages.json").read_text())

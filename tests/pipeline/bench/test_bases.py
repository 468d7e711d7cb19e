"""``tempens bench-bases`` end to end: both bases timed, each in its own process."""

from __future__ import annotations

import json

import pytest

from model.errors import InputError
from pipeline.cli import main


def test_bench_bases_writes_both_bases(tmp_path, parity_dir, tempens, mmtrans_base):
    shards, _, _ = mmtrans_base
    out = tmp_path / "bases.json"
    done = tempens("bench-bases", "--fixtures", parity_dir, "--av1-shards", shards,
                   "--scenes", "2", "--threads", "1", "--repeats", "1", "--warmup", "0",
                   "--out", out)
    report = json.loads(out.read_text())
    summary = report["summary"]
    assert summary["mmtrans"]["parameters"] == 2_208_989  # the public release's size
    assert summary["qcnet"]["parameters"] > summary["mmtrans"]["parameters"]
    assert summary["mmtrans"]["scenes"] == 2 and summary["qcnet"]["scenes"] >= 1
    for result in report["results"]:
        assert all(s["forward_s"] > 0 for s in result["scenes"])
    assert report["machine"]["threads"] == 1 and report["machine"]["load_average_before"]
    assert f"-> {out}" in done.stdout


def test_bad_counts_are_refused(tmp_path):
    with pytest.raises(InputError):
        main(["bench-bases", "--repeats", "0", "--out", str(tmp_path / "x.json")])

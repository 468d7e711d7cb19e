"""``tempens compare-reports`` (``make demo-check``): every row within the tolerance, or a
failure that names the figure."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from model.errors import InputError, StageError
from pipeline.cli import main
from pipeline.evaluate.report import METRIC_LABELS


def report(**means: float) -> dict:
    row = {"minADE6": 1.0, "minFDE6": 2.0, "MR6": 0.35, "brier_minFDE6": 2.6, "minADE1": 3.0,
           "minFDE1": 7.0}
    select = {"split": "select", "shard_fingerprint": "c" * 64, "world_seed": 2024}
    return {"methods": {"single_frame": {"means": dict(row)},
                        "learned_add": {"means": {**row, **means}}},
            "num_scenarios_scored": 600, "dataset": {"split": "val"},
            "base": {"path": "data/weights/b/base.ckpt", "sha256": "7" * 64},
            "selection": {"scored": {"split": "val", "shard_fingerprint": "a" * 64,
                                     "world_seed": 2024},
                          "base": {"split": "select", "shard_fingerprint": None,
                                   "world_seed": None},
                          "decoders": {"learned_add": select}}}


def write(folder: Path, reports: dict[str, dict]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name, r in reports.items():
        (folder / name).write_text(json.dumps(r))
    (folder / "study.json").write_text(json.dumps({"runs": []}))  # not an eval report
    return folder


def check(tmp_path: Path, fresh: dict, committed: dict | None = None) -> int:
    old = write(tmp_path / "committed", {"50_60-val.json": committed or report()})
    new = write(tmp_path / "fresh", {"50_60-val.json": fresh})
    return main(["compare-reports", "--committed", str(old), "--fresh", str(new)],
                report_errors=False)


def test_the_same_figures_pass_and_every_figure_is_compared(tmp_path, capsys):
    assert check(tmp_path, report()) == 0
    out = capsys.readouterr().out
    assert "1 reports, 12 figures, 0 outside the tolerance" in out
    result = json.loads((tmp_path / "fresh" / "compare.json").read_text())
    assert len(result["rows"]) == 2 * len(METRIC_LABELS) and not result["mismatches"]
    assert result["tolerance"] == {"rel": 0.02, "mr_pp": 1.0}


@pytest.mark.parametrize(("moved", "passes"), [
    ({"minFDE6": 2.0 * 1.019}, True), ({"minFDE6": 2.0 * 1.021}, False),
    ({"minADE1": 3.0 * 0.97}, False), ({"MR6": 0.359}, True), ({"MR6": 0.362}, False)])
def test_a_figure_outside_the_tolerance_fails_naming_it(tmp_path, moved, passes):
    if passes:
        assert check(tmp_path, report(**moved)) == 0
        return
    (metric,) = moved
    with pytest.raises(StageError, match=f"50_60-val.json learned_add {metric} "):
        check(tmp_path, report(**moved))


def test_what_no_floating_point_moves_must_agree_exactly(tmp_path):
    other_base = report()
    other_base["base"]["sha256"] = "8" * 64
    on_val = report()
    on_val["selection"]["decoders"]["learned_add"] = on_val["selection"]["scored"]
    fewer = {**report(), "num_scenarios_scored": 599}
    missing = report()
    del missing["methods"]["learned_add"]
    for fresh, field in ((other_base, "base_sha256"), (on_val, "selection"),
                         (fewer, "num_scenarios_scored"), (missing, "methods")):
        with pytest.raises(StageError, match=field):
            check(tmp_path, fresh)


def test_bad_folders_are_one_line_errors(tmp_path):
    with pytest.raises(InputError, match="no such folder"):
        main(["compare-reports", "--committed", str(tmp_path / "nope"), "--fresh",
              str(tmp_path)], report_errors=False)
    write(tmp_path / "empty", {})
    with pytest.raises(InputError, match="no eval-val report"):
        main(["compare-reports", "--committed", str(tmp_path / "empty"), "--fresh",
              str(tmp_path)], report_errors=False)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "50_60-val.json").write_text("{not json")
    with pytest.raises(InputError, match="50_60-val.json: not JSON"):
        main(["compare-reports", "--committed", str(tmp_path / "bad"), "--fresh",
              str(tmp_path)], report_errors=False)
    old = write(tmp_path / "c", {"50_60-val.json": report(), "50_60-select.json": report()})
    new = write(tmp_path / "f", {"50_60-val.json": report()})
    with pytest.raises(StageError, match="50_60-select.json: not in the fresh run"):
        main(["compare-reports", "--committed", str(old), "--fresh", str(new)],
             report_errors=False)

"""AV2-likeness statistics: each one on tracks of known shape and noise, the real fixtures'
figures, the bands, and ``synth-report --json``."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from scipy.signal import savgol_coeffs

from pipeline.cli import main
from pipeline.synth.geometry import arc
from pipeline.synth.likeness import (
    BANDS,
    SMOOTH_ORDER,
    SMOOTH_WINDOW,
    STATISTICS,
    Band,
    Figure,
    Row,
    Track,
    compare,
    ctrv_endpoint,
    endpoint_change,
    lane_offsets,
    likeness_table,
    measure,
    track_residuals,
)
from pipeline.synth.report import _scenario_files

#: A smoothing fit's residual of white noise of std s has std s * sqrt(1 - h), h the fit's
#: weight on the sample itself.
WHITE_NOISE_FACTOR = float(np.sqrt(1 - savgol_coeffs(SMOOTH_WINDOW, SMOOTH_ORDER)[5]))


def _track(xy: np.ndarray, heading: np.ndarray, category: int = 1) -> Track:
    velocity = np.gradient(xy, axis=0) / 0.1
    return Track("1", "vehicle", category, np.arange(len(xy)), xy, heading, velocity)


def _straight(steps: int = 110, speed: float = 10.0, angle: float = 0.5) -> np.ndarray:
    return np.arange(steps)[:, None] * speed * 0.1 * np.array([np.cos(angle), np.sin(angle)])


@pytest.fixture(scope="module")
def real(fixtures_root):
    return measure(_scenario_files(fixtures_root, 500))


@pytest.mark.parametrize("sigma", [0.003, 0.02])
def test_white_noise_reads_its_residual(sigma):
    rng = np.random.default_rng(3)
    lateral, along, heading = [], [], []
    for _ in range(20):
        xy = _straight() + rng.normal(0.0, sigma, (110, 2))
        residual = track_residuals(_track(xy, 0.5 + rng.normal(0.0, sigma, 110)))
        lateral.append(residual[0])
        along.append(residual[1])
        heading.append(residual[2])
    expected = sigma * WHITE_NOISE_FACTOR
    for got in (lateral, along, heading):
        assert np.median(got) == pytest.approx(expected, rel=0.1)


def test_a_noiseless_track_has_no_residual():
    residual = track_residuals(_track(_straight(), np.full(110, 0.5)))
    assert max(residual) < 1e-9


def test_a_standing_or_short_track_has_no_residual():
    assert track_residuals(_track(np.zeros((110, 2)), np.zeros(110))) is None
    assert track_residuals(_track(_straight(8), np.zeros(8))) is None


@pytest.mark.parametrize("smoothed", [False, True])
def test_constant_velocity_moves_no_endpoint(smoothed):
    assert endpoint_change(_straight(50), smoothed) < 1e-9


def test_ctrv_continues_a_circle():
    path, _ = arc(np.array([5.0, -3.0]), 0.4, 1 / 30, np.arange(110) * 0.8)
    assert np.allclose(ctrv_endpoint(path[:50], 60), path[109], atol=1e-6)
    assert endpoint_change(path[:50], smoothed=False) < 1e-9
    # A quadratic fit bends a circle a little, no more.
    assert endpoint_change(path[:50], smoothed=True) < 0.01


def test_noise_moves_the_endpoint_and_smoothing_steadies_it():
    xy = _straight(50) + np.random.default_rng(5).normal(0.0, 0.02, (50, 2))
    raw, smoothed = endpoint_change(xy, False), endpoint_change(xy, True)
    assert raw > 0.5 and smoothed < raw / 2


def test_lane_offsets_signed_aligned_and_gated():
    segments = np.array([[[0.0, 0.0], [10.0, 0.0]], [[10.0, 0.0], [20.0, 0.0]]])
    xy = np.array([[5.0, 0.3], [15.0, -0.2], [5.0, 0.3], [5.0, 2.5]])
    direction = np.array([0.0, 0.1, np.pi, 0.0])  # the third drives against the lane
    offset = lane_offsets(xy, direction, segments)
    assert offset[:2] == pytest.approx([0.3, -0.2])
    assert np.isnan(offset[2:]).all()


def test_real_fixtures_figures(real):
    assert len(real) == 4
    figures = {r.statistic.key: r.real for r in compare(real, real)}
    tracks = figures["tracks"]
    assert (tracks.value, tracks.low, tracks.high) == (108.5, 58, 145)
    assert figures["scored"].value == 25.5
    assert figures["churn"].value == 14.25
    assert figures["focal_speed"].value == pytest.approx(4.88, abs=0.01)
    assert figures["scored_still"].value == pytest.approx(65, abs=1)
    # The measurement, roughly (mm, deg, m).
    assert 0.5 < figures["residual_lateral"].value < 1.0
    assert 0.7 < figures["residual_along"].value < 1.3
    assert 0.02 < figures["heading_residual"].value < 0.04
    assert 1.3 < figures["heading_bias"].value < 2.0
    assert 1.7 < figures["heading_spread"].value < 2.4
    assert 0.1 < figures["lane_mad"].value < 0.2
    assert 0.4 < figures["endpoint_raw"].value < 0.8


def test_real_against_itself_is_inside_every_band(real):
    assert all(row.inside for row in compare(real, real))


def test_bands():
    scale = Band(0.5, 2.0, False, "")
    assert scale.contains(1.0, 1.9) and not scale.contains(1.0, 2.5)
    assert not scale.contains(1.0, 0.4) and scale.limits(3.0) == (1.5, 6.0)
    share = Band(-20.0, 20.0, True, "")
    assert share.contains(65.0, 50.0) and not share.contains(65.0, 5.0)
    assert share.limits(90.0) == (70.0, 100.0)
    assert scale.text() == "x1/2-x2" and share.text() == "-20/+20 pp"
    assert set(BANDS) == {s.key for s in STATISTICS}
    assert all(b.reason for b in BANDS.values())


def test_the_table_marks_an_out_of_band_value():
    statistic = next(s for s in STATISTICS if s.key == "tracks")
    rows = [Row(statistic, Figure(100.0, 60, 140), Figure(30.0, 10, 50)),
            Row(statistic, Figure(100.0, 60, 140), Figure(120.0, 80, 150))]
    assert [r.inside for r in rows] == [False, True]
    lines = likeness_table(rows).splitlines()
    assert lines[2].endswith("OUT") and lines[3].endswith("in")
    assert "100.0 (60-140)" in lines[2] and "50.0-200.0" in lines[2]


def test_fixtures_may_be_a_split_folder(fixtures_root):
    assert _scenario_files(fixtures_root / "val", 500) == _scenario_files(fixtures_root, 500)


def test_report_writes_the_likeness_json(synth_root, fixtures_root, tmp_path, capsys):
    out = tmp_path / "likeness.json"
    assert main(["synth-report", "--root", str(synth_root), "--fixtures", str(fixtures_root),
                 "--out", str(tmp_path / "g.png"), "--gallery", "1", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "AV2-likeness statistic" in text and "focal left" in text
    report = json.loads(out.read_text())
    assert report["real"]["scenarios"] == 4
    assert report["synthetic"]["scenarios"] == 15  # train and val: the test split has no future
    assert [r["key"] for r in report["rows"]] == [s.key for s in STATISTICS]
    for row in report["rows"]:
        value = row["synthetic"]
        value = value["value"] if isinstance(value, dict) else value
        low, high = row["band"]
        assert row["inside"] == (low <= value <= high)
    assert report["outside"] == [r["key"] for r in report["rows"] if not r["inside"]]


def test_report_refuses_fixtures_without_a_future(synth_root, fixtures_root, tmp_path, capsys):
    # The Austin scenario cut to its history, as in AV2's test split.
    source = next((fixtures_root / "val").glob("0a1e*"))
    folder = tmp_path / "test" / source.name
    folder.mkdir(parents=True)
    table = pq.read_table(source / f"scenario_{source.name}.parquet")
    history = table.filter(np.array(table["timestep"]) < 50)
    pq.write_table(history, folder / f"scenario_{source.name}.parquet")
    map_name = f"log_map_archive_{source.name}.json"
    (folder / map_name).write_bytes((source / map_name).read_bytes())
    assert main(["synth-report", "--root", str(synth_root), "--fixtures", str(tmp_path),
                 "--out", str(tmp_path / "g.png")]) == 2
    assert capsys.readouterr().err.startswith("tempens synth-report: error: --fixtures")
    assert not (tmp_path / "g.png").exists()

"""``tempens synth-report``: the manoeuvre classifier, the comparison table, the gallery."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.synth.geometry import unit
from pipeline.synth.report import classify_manoeuvre
from pipeline.synth.roads import build_road
from pipeline.synth.traffic import Plan, build_path


def _drive(curvature: float = 0.0, shift: float = 0.0, speed: float = 10.0):
    """A 110-step track: straight for 5 s, then bending at ``curvature`` (1/m) for at most a
    quarter turn, plus a lateral ``shift`` blended in over the future (a lane change)."""
    step = speed * 0.1
    travelled = np.clip(np.arange(110) - 49, 0, None) * step
    heading = np.clip(curvature * travelled, -np.pi / 2, np.pi / 2)
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(step * unit(heading[1:]), axis=0)])
    blend = np.clip((np.arange(110) - 60) / 30, 0, 1)
    xy = xy + shift * blend[:, None] * unit(heading + np.pi / 2)
    return xy, heading


@pytest.mark.parametrize(("curvature", "shift", "expected"), [
    (0.0, 0.0, "straight"), (1 / 15, 0.0, "left"), (-1 / 15, 0.0, "right"),
    (0.0, 3.5, "lane_change_left"), (0.0, -3.5, "lane_change_right"),
    (1 / 400, 0.0, "straight"),  # a gentle curve is not a lane change
])
def test_classify_manoeuvre(curvature, shift, expected):
    assert classify_manoeuvre(*_drive(curvature, shift)) == expected


def test_classify_a_standing_vehicle():
    xy = np.zeros((110, 2))
    assert classify_manoeuvre(xy, np.zeros(110)) == "stationary"


def test_lane_change_path_is_classified():
    net = build_road(np.random.default_rng(1), np.array([3000.0, -2000.0]))
    arm = net.arms[0]
    lanes = arm.lanes(1)
    plan = Plan(0, 1, lanes[1].index, 300.0, change_to=lanes[0].index, change_at=(245.0, 210.0))
    path = build_path(net, plan).points[::2][:110]  # 1 m apart: 10 m/s at 10 Hz
    heading = np.arctan2(*np.gradient(path, axis=0)[:, ::-1].T)
    assert classify_manoeuvre(path, heading) == "lane_change_left"


def test_report_prints_both_datasets_and_writes_the_gallery(synth_root, fixtures_root,
                                                            tmp_path, capsys):
    out = tmp_path / "gallery.png"
    assert main(["synth-report", "--root", str(synth_root), "--fixtures",
                 str(fixtures_root), "--out", str(out), "--gallery", "2"]) == 0
    text = capsys.readouterr().out
    assert "real AV2 fixtures" in text and "focal left" in text and "tracks/scenario" in text
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert out.stat().st_size > 20_000


def test_report_refuses_a_missing_root(tmp_path, capsys):
    assert main(["synth-report", "--root", str(tmp_path / "none"), "--out",
                 str(tmp_path / "g.png")]) == 2
    assert not (tmp_path / "g.png").exists()

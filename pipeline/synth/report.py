"""``tempens synth-report``: the synthetic world's statistics beside the real fixtures', and a
PNG gallery of a few scenarios (lanes, crossings, tracks, the focal highlighted).

Everything is computed from the files alone, the same way for both datasets: the focal's
manoeuvre comes from its future trajectory (heading change for turns; the lateral offset from
a constant-curvature arc for lane changes), so the comparison needs no generator internals.
A second table (``pipeline.synth.likeness``) compares track noise, lane keeping and scene
statistics against bands around the real figures; ``--json`` writes it for other code.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow.parquet as pq

from model.variant import BENCHMARK_OBSERVED, TOTAL_STEPS
from pipeline.files import atomic_write
from pipeline.options import AV2_FIXTURES, data_path, spec_from_args
from pipeline.synth.geometry import arc, wrap
from pipeline.synth.likeness import compare, likeness_table, measure

if TYPE_CHECKING:
    from matplotlib.axes import Axes

OBJECT_TYPES = ("vehicle", "pedestrian", "motorcyclist", "cyclist", "bus", "static", "background",
                "construction", "riderless_bicycle", "unknown")
MANOEUVRES = ("left", "straight", "right", "lane_change_left", "lane_change_right", "stationary")
#: A net heading change beyond this over the future is a turn (degrees).
TURN_DEGREES = 30.0
#: A lateral offset beyond this from the constant-curvature arc is a lane change (m).
LANE_CHANGE_OFFSET = 1.8
_COLUMNS = ["track_id", "object_type", "object_category", "timestep", "position_x", "position_y",
            "heading", "velocity_x", "velocity_y", "focal_track_id"]


def classify_manoeuvre(xy: np.ndarray, heading: np.ndarray) -> str:
    """The manoeuvre of a full track, ``xy`` ``(110, 2)`` and ``heading`` ``(110,)``, over
    the predicted future (steps 50-109)."""
    future = xy[BENCHMARK_OBSERVED - 1:]
    length = float(np.linalg.norm(np.diff(future, axis=0), axis=1).sum())
    if length < 5.0:
        return "stationary"

    def mean_angle(a: np.ndarray) -> float:
        return float(np.angle(np.exp(1j * a).mean()))

    h0 = mean_angle(heading[BENCHMARK_OBSERVED - 3:BENCHMARK_OBSERVED + 2])
    h1 = mean_angle(heading[-5:])
    turn = float(np.degrees(wrap(h1 - h0)))
    if turn > TURN_DEGREES:
        return "left"
    if turn < -TURN_DEGREES:
        return "right"
    expected = arc(future[0], h0, np.radians(turn) / length, np.array([length]))[0][0]
    offset = future[-1] - expected
    lateral = float(np.cos(h1) * offset[1] - np.sin(h1) * offset[0])  # left of the end heading
    if lateral > LANE_CHANGE_OFFSET:
        return "lane_change_left"
    if lateral < -LANE_CHANGE_OFFSET:
        return "lane_change_right"
    return "straight"


@dataclass
class ScenarioStats:
    tracks: int
    categories: Counter
    types: Counter
    manoeuvre: str | None  # None without a future (test split)
    focal_speed: float  # at the last observed step (m/s)
    vehicle_speeds: np.ndarray  # speeds of moving vehicle rows (m/s)
    track_steps: float  # mean rows per track


def scenario_stats(parquet: Path) -> ScenarioStats:
    """Statistics of one scenario file."""
    table = pq.read_table(parquet, columns=_COLUMNS).to_pydict()
    track = np.array(table["track_id"])
    kind = np.array(table["object_type"])
    step = np.array(table["timestep"])
    xy = np.stack([table["position_x"], table["position_y"]], axis=1)
    speed = np.hypot(table["velocity_x"], table["velocity_y"])
    focal = track == table["focal_track_id"][0]
    ids, first = np.unique(track, return_index=True)
    manoeuvre = None
    if step[focal].max() == TOTAL_STEPS - 1 and focal.sum() == TOTAL_STEPS:
        manoeuvre = classify_manoeuvre(xy[focal], np.array(table["heading"])[focal])
    last = focal & (step == BENCHMARK_OBSERVED - 1)
    vehicles = np.isin(kind, ["vehicle", "bus"]) & (speed > 0.5)
    return ScenarioStats(len(ids), Counter(np.array(table["object_category"])[first].tolist()),
                         Counter(kind[first].tolist()), manoeuvre, float(speed[last][0]),
                         speed[vehicles], len(track) / len(ids))


def _scenario_files(root: Path, limit: int) -> list[Path]:
    """Up to ``limit`` scenario files per split of an AV2-format root
    (``<split>/<id>/scenario_<id>.parquet``); a split folder itself counts as one split."""
    splits = [root] if any(root.glob("*/scenario_*.parquet")) else sorted(
        p for p in root.iterdir() if p.is_dir())
    files = []
    for split in splits:
        files += sorted(split.glob("*/scenario_*.parquet"))[:limit]
    return files


def _spread(files: list[Path], count: int) -> list[Path]:
    """``count`` of ``files`` evenly spaced over the list (so over every split), in order."""
    if len(files) <= count:
        return files
    return [files[i] for i in np.linspace(0, len(files) - 1, count).round().astype(int)]


def _summary(stats: list[ScenarioStats]) -> dict[str, str]:
    """Rows of the comparison table for one dataset."""
    rows: dict[str, str] = {"scenarios": str(len(stats))}
    with_future = [s.manoeuvre for s in stats if s.manoeuvre is not None]
    counts = Counter(with_future)
    for m in MANOEUVRES:
        share = 100 * counts[m] / max(len(with_future), 1)
        rows[f"focal {m}"] = f"{counts[m]} ({share:.0f} %)"
    focal = np.array([s.focal_speed for s in stats])
    rows["focal speed @t49 p10/p50/p90"] = "/".join(f"{v:.1f}" for v in np.percentile(
        focal, [10, 50, 90]))
    speeds = np.concatenate([s.vehicle_speeds for s in stats])
    rows["moving vehicle speed p50/p90/max"] = (
        "/".join(f"{v:.1f}" for v in np.percentile(speeds, [50, 90])) + f"/{speeds.max():.1f}"
        if len(speeds) else "-")
    tracks = np.array([s.tracks for s in stats])
    rows["tracks/scenario min/p50/max"] = f"{tracks.min()}/{np.median(tracks):.0f}/{tracks.max()}"
    total = sum((s.categories for s in stats), Counter())
    names = {0: "fragment", 1: "unscored", 2: "scored", 3: "focal"}
    for c in sorted(names):
        rows[f"{names[c]} tracks/scenario"] = f"{total[c] / len(stats):.1f}"
    types = sum((s.types for s in stats), Counter())
    for kind in OBJECT_TYPES:
        rows[f"{kind} tracks/scenario"] = f"{types[kind] / len(stats):.1f}"
    rows["rows per track (mean)"] = f"{np.mean([s.track_steps for s in stats]):.1f}"
    return rows


def comparison_table(synth: list[ScenarioStats], real: list[ScenarioStats]) -> str:
    """A plain-text table: statistic | synthetic | real fixtures."""
    left, right = _summary(synth), _summary(real)
    width = max(len(k) for k in left)
    col = max(len(v) for v in left.values()) + 2
    lines = [f"{'statistic':<{width}}  {'synthetic':<{col}}real AV2 fixtures",
             "-" * (width + col + 20)]
    lines += [f"{k:<{width}}  {left[k]:<{col}}{right[k]}" for k in left]
    return "\n".join(lines)


_TYPE_COLOURS = {"vehicle": "tab:blue", "bus": "tab:purple", "pedestrian": "tab:green",
                 "cyclist": "tab:orange", "motorcyclist": "tab:cyan"}


def draw_scenario(ax: Axes, parquet: Path, title: str) -> None:
    """Map and tracks of one scenario on ``ax``, framed on the focal's position at t49."""
    sid = parquet.stem.removeprefix("scenario_")
    world = json.loads((parquet.parent / f"log_map_archive_{sid}.json").read_text())
    for area in world["drivable_areas"].values():
        ring = np.array([[p["x"], p["y"]] for p in area["area_boundary"]])
        ax.fill(ring[:, 0], ring[:, 1], color="0.9", zorder=0)
    for lane in world["lane_segments"].values():
        for side in ("left", "right"):
            line = np.array([[p["x"], p["y"]] for p in lane[f"{side}_lane_boundary"]])
            mark = lane[f"{side}_lane_mark_type"]
            colour = "goldenrod" if "YELLOW" in mark else "0.55" if mark != "NONE" else "0.8"
            ax.plot(line[:, 0], line[:, 1], color=colour, lw=0.5, zorder=1)
        center = np.array([[p["x"], p["y"]] for p in lane["centerline"]])
        ax.plot(center[:, 0], center[:, 1], color="0.75", lw=0.3, ls=":", zorder=1)
    for crossing in world["pedestrian_crossings"].values():
        e1 = np.array([[p["x"], p["y"]] for p in crossing["edge1"]])
        e2 = np.array([[p["x"], p["y"]] for p in crossing["edge2"]])
        ring = np.concatenate([e1, e2[::-1]])
        ax.fill(ring[:, 0], ring[:, 1], facecolor="none", edgecolor="0.4", hatch="////",
                lw=0.3, zorder=1)
    table = pq.read_table(parquet, columns=_COLUMNS).to_pydict()
    track = np.array(table["track_id"])
    step = np.array(table["timestep"])
    xy = np.stack([table["position_x"], table["position_y"]], axis=1)
    focal_id = table["focal_track_id"][0]
    kinds = dict(zip(table["track_id"], table["object_type"], strict=True))
    for tid in np.unique(track):
        rows = track == tid
        past, future = rows & (step < BENCHMARK_OBSERVED), rows & (step >= BENCHMARK_OBSERVED - 1)
        special = tid in (focal_id, "AV")
        colour = "red" if tid == focal_id else "black" if tid == "AV" else _TYPE_COLOURS.get(
            kinds[tid], "0.5")
        lw, z = (2.0, 5) if special else (0.9, 3)
        if past.sum() > 1:
            ax.plot(xy[past, 0], xy[past, 1], color=colour, lw=lw, zorder=z)
        if future.sum() > 1:
            ax.plot(xy[future, 0], xy[future, 1], color=colour, lw=lw, ls="--", zorder=z)
        ax.plot(*xy[rows][-1 if past.sum() == 0 else np.flatnonzero(past[rows])[-1]], "o",
                color=colour, ms=3.5 if special else 2, zorder=z)
    centre = xy[(track == focal_id) & (step == BENCHMARK_OBSERVED - 1)][0]
    ax.set_xlim(centre[0] - 60, centre[0] + 60)
    ax.set_ylim(centre[1] - 60, centre[1] + 60)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=8)
    ax.tick_params(labelsize=6)


def gallery(files: list[tuple[Path, str]], out: Path) -> None:
    """Write a grid of scenario drawings to ``out`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = 3
    rows = -(-len(files) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 5 * rows), squeeze=False)
    for ax in axes.flat[len(files):]:
        ax.axis("off")
    for ax, (path, title) in zip(axes.flat, files, strict=False):
        draw_scenario(ax, path, title)
    fig.suptitle("red: focal (solid history, dashed future) · black: AV · blue vehicles · "
                 "green pedestrians · orange cyclists · hatched: crosswalks", fontsize=9)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _gallery_picks(files: list[Path], stats: list[ScenarioStats], count: int
                   ) -> list[tuple[Path, ScenarioStats]]:
    """Up to ``count`` scenarios with a future: one per manoeuvre first, then in file order."""
    usable = [(p, s) for p, s in zip(files, stats, strict=True) if s.manoeuvre]
    first = {}
    for path, st in usable:
        first.setdefault(st.manoeuvre, (path, st))
    picked = list(first.values())[:count]
    taken = {path for path, _ in picked}
    picked += [x for x in usable if x[0] not in taken][:count - len(picked)]
    return picked


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--root", type=Path, default=data_path("av2-synth"),
                        help="synthetic world (default: data/av2-synth)")
    parser.add_argument("--fixtures", type=Path, default=AV2_FIXTURES,
                        help="real AV2 scenarios (default: ../shared/av2-fixtures)")
    parser.add_argument("--out", type=Path, default=data_path("av2-synth-report", "gallery.png"),
                        help="gallery PNG (default: data/av2-synth-report/gallery.png)")
    parser.add_argument("--max-scenarios", type=int, default=500,
                        help="scenarios read per split (default: 500)")
    parser.add_argument("--gallery", type=int, default=5,
                        help="synthetic scenarios in the gallery, beside one real (default: 5)")
    parser.add_argument("--likeness-scenarios", type=int, default=300,
                        help="synthetic scenarios the likeness table reads, spread over the "
                             "splits read (default: 300)")
    parser.add_argument("--json", type=Path, default=None, metavar="PATH",
                        help="also write the likeness rows (real, synthetic, band, inside) "
                             "as JSON")


@dataclass(frozen=True)
class SynthReportSpec:
    """``synth-report`` as a study's stage: a world's likeness to the real fixtures."""

    root: Path
    fixtures: Path
    out: Path  # the gallery PNG
    json: Path | None = None
    max_scenarios: int = 500
    gallery: int = 5
    likeness_scenarios: int = 300


def run(args: argparse.Namespace) -> int:
    return synth_report(spec_from_args(SynthReportSpec, args))


def synth_report(spec: SynthReportSpec) -> int:
    """Print the world's statistics and likeness beside the fixtures', write the gallery
    (and the likeness JSON); -> the exit status."""
    for path in (spec.root, spec.fixtures):
        if not path.is_dir():
            print(f"tempens synth-report: error: {path} is not a directory", file=sys.stderr)
            return 2
    synth_files = _scenario_files(spec.root, spec.max_scenarios)
    real_files = _scenario_files(spec.fixtures, spec.max_scenarios)
    if not synth_files or not real_files:
        print("tempens synth-report: error: no scenario_*.parquet files found", file=sys.stderr)
        return 2
    synth = [scenario_stats(p) for p in synth_files]
    print(comparison_table(synth, [scenario_stats(p) for p in real_files]))
    real_likeness = measure(real_files)
    synth_likeness = measure(_spread(synth_files, spec.likeness_scenarios))
    for name, found in (("--fixtures", real_likeness), ("--root", synth_likeness)):
        if not found:
            print(f"tempens synth-report: error: {name} has no scenario with a future "
                  f"(steps 50-109)", file=sys.stderr)
            return 2
    rows = compare(real_likeness, synth_likeness)
    print()
    print(likeness_table(rows))
    outside = [r.statistic.key for r in rows if not r.inside]
    print(f"{len(rows) - len(outside)} of {len(rows)} synthetic figures inside their bands "
          f"(real: {len(real_likeness)} scenarios, synthetic: {len(synth_likeness)})")
    if spec.json is not None:
        spec.json.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps({
            "real": {"root": str(spec.fixtures), "scenarios": len(real_likeness)},
            "synthetic": {"root": str(spec.root), "scenarios": len(synth_likeness)},
            "rows": [r.as_json() for r in rows], "outside": outside}, indent=2) + "\n"
        atomic_write(spec.json, lambda tmp: tmp.write_text(text))
        print(f"likeness: {spec.json}")
    picked = [(path, f"synthetic {path.parent.parent.name}/{path.parent.name[:8]}: "
                     f"{stats.manoeuvre}, {stats.tracks} tracks")
              for path, stats in _gallery_picks(synth_files, synth, spec.gallery)]
    real_stats = scenario_stats(real_files[0])
    picked.append((real_files[0], f"real AV2 {real_files[0].parent.name[:8]}: "
                                  f"{real_stats.manoeuvre}, {real_stats.tracks} tracks"))
    gallery(picked, spec.out)
    print(f"gallery: {spec.out}")
    return 0

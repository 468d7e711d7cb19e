"""``tempens replay``: one scenario streamed through the online predictor, as an animated GIF.

Like the paper's Fig. 1, each GIF frame is one predicted step, centred on the focal agent:
the map (lane boundaries, centrelines, crosswalks), every observed agent's last T steps, the
focal agent's single-frame base prediction (orange, the paper's baseline colour) and its
temporally ensembled prediction (blue), K modes each with opacity by probability, and the
ground-truth future (dashed) where the scenario has it.

The predictor runs with incremental encoding. Steps ``--first`` to ``--last`` are drawn; the
M-1 steps before ``--first`` are predicted too (their mode queries make up the first drawn
ensemble), earlier ones only observed. Without checkpoints the models are random-init
``small`` ones: the output then only shows the pipeline, and says so.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Polygon
from PIL import Image

from model.aggregation.checkpoint import init_from_base, load_aggregation
from model.aggregation.decoder import AggregationDecoder
from model.checkpoint import CheckpointError, sha256_file
from model.errors import InputError
from model.online.predictor import Frame, OnlinePredictor, Prediction
from model.qcnet.checkpoint import check_base_variant, load_base
from model.qcnet.config import QCNetConfig
from model.qcnet.network import QCNet
from model.variant import Variant, get_variant
from pipeline.errors import ScenarioError
from pipeline.online.scenes import record_frames
from pipeline.options import add_base_ckpt, add_device, add_variant
from pipeline.shards.scenario import ScenarioRecord, load_scenario

SINGLE_COLOUR = "tab:orange"
ENSEMBLE_COLOUR = "tab:blue"


class ReplayError(InputError):
    """Inputs the replay cannot use (scenario, checkpoints or steps), with the reason."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", type=Path, required=True,
                        help="scenario folder: scenario_<id>.parquet + log_map_archive_<id>.json")
    add_base_ckpt(parser, required=False)
    parser.add_argument("--agg-ckpt", type=Path, default=None,
                        help="aggregation decoder trained on --base-ckpt's mode queries")
    add_variant(parser, default=None, help="streaming variant (default: the decoder's, else "
                                           "50_60)")
    parser.add_argument("--first", type=int, default=None,
                        help="first drawn step (default T-1, the first full window)")
    parser.add_argument("--last", type=int, default=None,
                        help="last drawn step (default: the scenario's last)")
    parser.add_argument("--track", default=None, help="track to show (default: the focal one)")
    parser.add_argument("--extent", type=float, default=60.0, help="half-width of the view, m")
    parser.add_argument("--fps", type=float, default=10.0, help="GIF frames per second")
    parser.add_argument("--seed", type=int, default=0, help="seed of random-init models")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    add_device(parser)
    parser.add_argument("--out", type=Path, required=True, help="the GIF to write")


def load_models(base_ckpt: Path | None, agg_ckpt: Path | None, variant_name: str | None,
                seed: int) -> tuple[QCNet, AggregationDecoder, Variant, list[str]]:
    """The frozen base and aggregation decoder -> (base, decoder, variant, warnings).

    Raises ``ReplayError``, or the checkpoint loaders' ``CheckpointError`` / ``OSError``, on
    unusable arguments.
    """
    warnings = []
    try:
        variant = get_variant(variant_name or "50_60")
    except ValueError as err:
        raise ReplayError(str(err)) from None
    agg = None
    if agg_ckpt is not None:
        if base_ckpt is None:
            raise ReplayError("--agg-ckpt needs --base-ckpt: the decoder aggregates the mode "
                              "queries of the base it was trained with")
        agg, card = load_aggregation(agg_ckpt, expect_base_sha=sha256_file(base_ckpt))
        if variant_name is not None and variant.name != card.variant:
            raise ReplayError(f"--variant {variant_name} but {agg_ckpt} was trained for "
                              f"{card.variant}")
        variant = get_variant(card.variant)
    if base_ckpt is not None:
        base = load_base(base_ckpt, variant=variant)
        if agg_ckpt is not None:
            card.check_fits(base.config, variant, agg_ckpt)
    else:
        torch.manual_seed(seed)
        base = QCNet(QCNetConfig.for_variant(variant, "small")).eval()
        warnings.append("no --base-ckpt/--agg-ckpt: random-init 'small' models, the "
                        "predictions are meaningless (the GIF only shows the pipeline)")
    cfg = base.config
    check_base_variant(cfg, variant, base_ckpt or "the random-init base")
    if agg is None:
        agg = AggregationDecoder(cfg, "add", variant.horizon_slice(variant.latest_step))
        init_from_base(agg, base.decoder.state_dict())
        agg.eval()
        if base_ckpt is not None:
            warnings.append("no --agg-ckpt: an untrained 'add' aggregation decoder started "
                            "from the base decoder's weights")
    return base, agg, variant, warnings


def _segments(points: np.ndarray, counts: np.ndarray) -> list[list[np.ndarray]]:
    """Flat points [sum(counts), 3] split per row of ``counts`` [R, C] -> R lists of C [n, 2]."""
    if not counts.size:
        return []
    ends = np.cumsum(counts.reshape(-1))
    parts = np.split(points[:, :2], ends[:-1])
    width = counts.shape[1]
    return [parts[i:i + width] for i in range(0, len(parts), width)]


class Renderer:
    """Draws one scenario's frames on a fixed figure: the map once, the agents per frame."""

    def __init__(self, record: ScenarioRecord, track_row: int, window: int, extent: float,
                 note: str) -> None:
        self.record, self.row, self.window, self.extent = record, track_row, window, extent
        self.note = note
        self.figure = Figure(figsize=(6.4, 6.4), dpi=100)
        self.canvas = FigureCanvasAgg(self.figure)
        ax = self.ax = self.figure.add_axes((0.02, 0.02, 0.96, 0.88))
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        lanes = _segments(record.lane_points, record.lane_counts)
        ax.add_collection(LineCollection([b for left, right, _ in lanes for b in (left, right)],
                                         colors="0.55", linewidths=0.8, zorder=1))
        ax.add_collection(LineCollection([centre for _, _, centre in lanes], colors="0.8",
                                         linewidths=0.6, linestyles=(0, (2, 3)), zorder=1))
        for edge1, edge2 in _segments(record.crosswalk_points, record.crosswalk_counts):
            ax.add_patch(Polygon(np.concatenate([edge1, edge2[::-1]]), closed=True,
                                 facecolor="0.9", edgecolor="0.7", linewidth=0.5, zorder=0))
        ax.legend(handles=[
            Line2D([], [], color="0.3", label="agents' history"),
            Line2D([], [], color="k", lw=1.2, ls="--", label="ground truth"),
            Line2D([], [], color=SINGLE_COLOUR, lw=1.5, label="single-frame base"),
            Line2D([], [], color=ENSEMBLE_COLOUR, lw=1.5, label="temporal ensembling"),
        ], loc="lower left", fontsize=7, framealpha=0.8)
        self.dynamic: list = []

    def _history(self, row: int, step: int) -> np.ndarray:
        """The track's observed positions in the last T steps up to ``step`` -> [n, 2]."""
        lo = max(0, step - self.window + 1)
        seen = self.record.observed[row, lo:step + 1]
        return self.record.position[row, lo:step + 1][seen]

    def _modes(self, traj: torch.Tensor, prob: torch.Tensor, colour: str, zorder: int) -> None:
        """K trajectories [K, S, 2] with probabilities [K]: opacity by probability."""
        alpha = (0.15 + 0.85 * prob / prob.max()).clamp(max=1.0).tolist()
        for k, path in enumerate(traj.numpy()):
            self.dynamic += self.ax.plot(path[:, 0], path[:, 1], color=colour, lw=1.5,
                                         alpha=alpha[k], zorder=zorder)
            self.dynamic.append(self.ax.scatter(path[-1:, 0], path[-1:, 1], s=10, color=colour,
                                                alpha=alpha[k], zorder=zorder))

    def draw(self, frame: Frame, pred: Prediction) -> Image.Image:
        """The frame's picture: map, histories, the track's predictions and future."""
        for artist in self.dynamic:
            artist.remove()
        self.dynamic = []
        ax, record, step = self.ax, self.record, frame.step
        row_of = {str(t): i for i, t in enumerate(record.track_id)}
        others = [self._history(row_of[t], step) for t in frame.track_id
                  if row_of[t] != self.row]
        self.dynamic.append(ax.add_collection(LineCollection(
            [h for h in others if len(h) > 1], colors="0.3", linewidths=1.0, zorder=2)))
        if others:
            now = np.stack([h[-1] for h in others])
            self.dynamic.append(ax.scatter(now[:, 0], now[:, 1], s=8, color="0.3", zorder=2))
        focal = self._history(self.row, step)
        centre = record.position[self.row, step]
        if len(pred.track_id):
            future = slice(step + 1, step + 1 + pred.single_traj.shape[2])
            seen = record.observed[self.row, future]
            truth = record.position[self.row, future][seen]
            if len(truth):
                self.dynamic += ax.plot(truth[:, 0], truth[:, 1], "k--", lw=1.2, zorder=7)
            self._modes(pred.single_traj[0], pred.single_prob[0], SINGLE_COLOUR, 4)
            self._modes(pred.traj[0], pred.prob[0], ENSEMBLE_COLOUR, 5)
            status = f"ensemble of {int(pred.num_frames[0])} frames"
        else:
            status = "track not observed"
            if len(focal):
                centre = focal[-1]
        if len(focal):
            self.dynamic += ax.plot(focal[:, 0], focal[:, 1], color="tab:red", lw=2.0, zorder=6)
            self.dynamic.append(ax.scatter(focal[-1:, 0], focal[-1:, 1], s=30, color="tab:red",
                                           zorder=6))
        ax.set_xlim(centre[0] - self.extent, centre[0] + self.extent)
        ax.set_ylim(centre[1] - self.extent, centre[1] + self.extent)
        self.dynamic.append(self.figure.text(
            0.02, 0.93, f"{record.scenario_id[:8]}  step {step} (t = {step / 10:.1f} s), "
            f"{status}\n{self.note}", fontsize=8, va="bottom"))
        self.canvas.draw()
        return Image.fromarray(np.asarray(self.canvas.buffer_rgba())[..., :3].copy())


def replay(record: ScenarioRecord, predictor: OnlinePredictor, track: str, first: int,
           last: int, renderer: Renderer) -> list[Image.Image]:
    """Stream steps 0..``last`` through ``predictor`` -> one picture per step ``first..last``."""
    warm = max(0, first - predictor.num_frames + 1)
    images = []
    for frame in record_frames(record, last=last):
        if frame.step < warm:
            predictor.observe(frame)
            continue
        drawn = frame.step >= first
        wanted = [track] if drawn and track in frame.track_id else []
        pred = predictor.step(frame, wanted)
        if drawn:
            images.append(renderer.draw(frame, pred))
    return images


def _check_steps(first: int, last: int, num_steps: int) -> None:
    if not 0 <= first <= last < num_steps:
        raise ReplayError(f"steps --first {first} .. --last {last} must satisfy "
                          f"0 <= first <= last < {num_steps} (the scenario's steps)")


@torch.no_grad()
def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    try:
        if not args.scenario.is_dir():
            raise ReplayError(f"scenario directory {args.scenario} does not exist")
        # The models first: checking them takes a second, decoding a scenario may not.
        base, agg, variant, warnings = load_models(args.base_ckpt, args.agg_ckpt, args.variant,
                                                   args.seed)
        record = load_scenario(args.scenario)
        first = variant.num_historical_steps - 1 if args.first is None else args.first
        last = record.num_steps - 1 if args.last is None else args.last
        _check_steps(first, last, record.num_steps)
        track = str(record.track_id[record.focal_index]) if args.track is None else args.track
        rows = np.flatnonzero(record.track_id.astype(str) == track)
        if not len(rows):
            raise ReplayError(f"track {track!r} is not in {args.scenario}")
    except (ReplayError, ScenarioError, CheckpointError, OSError) as err:
        print(f"tempens replay: error: {err}", file=sys.stderr)
        return 2
    for warning in warnings:
        print(f"WARNING: {warning}")
    predictor = OnlinePredictor(base, agg, variant.num_frames, "incremental", device=args.device)
    predictor.set_map(record.map_features)
    note = ("RANDOM WEIGHTS: predictions are meaningless" if args.base_ckpt is None
            else f"base {args.base_ckpt.name}, decoder "
                 f"{args.agg_ckpt.name if args.agg_ckpt else 'untrained'}")
    renderer = Renderer(record, int(rows[0]), variant.num_historical_steps, args.extent, note)
    images = replay(record, predictor, track, first, last, renderer)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(f".{args.out.name}.tmp")
    images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                   duration=round(1000 / args.fps), loop=0)
    os.replace(tmp, args.out)
    print(f"replay: {len(images)} frames (steps {first}-{last}) of track {track} "
          f"({variant.name}, M={variant.num_frames}) -> {args.out}")
    return 0

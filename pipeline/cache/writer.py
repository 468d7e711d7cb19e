"""One cache task: run the frozen base over the M windows of a part's scenarios, write the part.

Per scenario, the targets are the latest window's agents of the wanted categories (focal;
focal and scored with ``agents="scored"``) that the base predicts there (observed at the
current step, ``mask_dst``) and, where ground truth exists, with a valid step in the
evaluation interval. The base runs in eval mode on the variant's M frame windows, in one
of two builds (``BUILDS``): ``shared`` (the default) encodes the scenario's map once and each
agent-step once for all M frames (``model.qcnet.frames``), then decodes the M frames; ``plain``,
the reference, runs the whole base on each window, several windows per forward (as many as
fit the edge budget, see ``model.qcnet.budget``). Both give the same tensors (a test compares
them). For each target the task keeps the refined mode queries,
the mode logits and ``loc_refine`` sliced to the horizon and moved from that frame's agent
frame into the latest one. From the latest frame it keeps the decoder inputs of the targets
and, per scene, of the neighbours and polygons within the decoder's radii of them (see
``prune_scene``), so a decoder can be rerun without the encoder.

The part is written under ``.tmp/`` and renamed into ``parts/`` when complete: a killed task
leaves no part, a rerun computes it again with the same batching and the same bytes.
"""

from __future__ import annotations

import os
import shutil
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import zarr
from torch import Tensor

from model.base import MMTRANS, QCNET
from model.bases import BaseCard, load_frozen
from model.mmtrans.modes import mode_features
from model.qcnet.batch import collate, to_device
from model.qcnet.budget import plan_batches, window_edges
from model.qcnet.config import QCNetConfig
from model.qcnet.frames import FrameTiming, encode_frames
from model.qcnet.graph import MAX_NEIGHBORS, radius_search
from model.qcnet.modules.decoder import DecoderInputs
from model.qcnet.network import QCNet
from model.variant import Variant, get_variant
from pipeline.cache.store import (
    GT_FIELDS,
    MMTRANS_POSE_STEPS,
    NBR_FIELDS,
    PL_FIELDS,
    POSE_FIELDS,
    SAMPLE_FIELDS,
    SCENE_FIELDS,
    field_dtype,
    part_name,
    row_chunk,
    stored_fields,
    write_array,
)
from pipeline.cluster import path_tag
from pipeline.shards.reader import ShardStore
from pipeline.shards.scenario import ScenarioRecord
from pipeline.shards.windows import cut_window

#: AV2 track categories of the targets (2 = SCORED, 3 = FOCAL).
TARGET_CATEGORIES: dict[str, tuple[int, ...]] = {"focal": (3,), "scored": (2, 3)}
#: How the M frames are encoded: each agent-step once for all frames, or each window alone.
BUILDS = ("shared", "plain")

# Loaded once per worker process: (checkpoint sha256, device) -> model, (root, split) -> store.
_MODELS: dict[tuple[str, str], tuple[torch.nn.Module, BaseCard]] = {}
_SHARDS: dict[tuple[str, str], ShardStore] = {}


@dataclass(frozen=True)
class PartTask:
    """Which scenarios go into which part, and how to compute it; plain data for Dask."""

    index: int
    scenarios: tuple[int, ...]  # indices into the ShardStore, in manifest order
    shards: str
    split: str
    variant: str
    store: str
    base_ckpt: str
    base_sha256: str
    agents: str
    dtype: str
    device: str
    windows_per_batch: int | None  # cap on windows per forward (None: the budget only)
    sample_block: int
    threads: int | None = None  # torch intra-op threads of the worker (None: leave as is)
    batch_edges: int | None = None  # encoder edges per forward (``model.qcnet.budget``)
    build: str = "shared"  # one of BUILDS

    @property
    def name(self) -> str:
        return part_name(self.index)

    @property
    def key(self) -> str:
        """Its Dask task key: what the dashboard and ``bench-soak``'s timeline show. The
        store's path is in it, so two stores built on one scheduler at once never share one."""
        return f"cache-{self.variant}-{self.split}-part-{self.name}-{path_tag(self.store)}"

    @property
    def path(self) -> Path:
        return Path(self.store) / "parts" / self.name


@dataclass
class Timing:
    """Seconds spent per stage of a task (the benchmark's breakdown)."""

    prepare: float = 0.0  # decode records, cut windows, pick targets
    forward: float = 0.0  # collate + base forward (the sum of the next three and collation)
    map: float = 0.0  # the map encoder
    encoder: float = 0.0  # the agent encoder
    restart: float = 0.0  # of which (shared build) the later frames' steps computed again
    decoder: float = 0.0  # the decoder's graph and its forward
    extract: float = 0.0  # pick rows, transform, prune
    write: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return {"prepare_s": self.prepare, "forward_s": self.forward, "map_s": self.map,
                "encoder_s": self.encoder, "restart_s": self.restart, "decoder_s": self.decoder,
                "extract_s": self.extract, "write_s": self.write}


@dataclass
class _Scenario:
    """One scenario's targets and what the frames' forwards have produced for them so far."""

    scenario_id: str
    track_id: list[str]
    category: np.ndarray  # [B] uint8
    rows: list[np.ndarray]  # per frame: [B] row of each target in that window, -1 if absent
    gt: np.ndarray | None  # [B, H, 2] city positions (float64)
    gt_mask: np.ndarray | None  # [B, H]
    queries: np.ndarray  # [B, M, K, D]
    loc: np.ndarray  # [B, M, K, H, 2] in each frame's agent frame
    pi: np.ndarray  # [B, M, K]
    origin: np.ndarray  # [B, M, 2] each frame's agent-frame origin (city)
    heading: np.ndarray  # [B, M]
    latest: dict[str, np.ndarray] = field(default_factory=dict)
    pending: int = 0  # windows not yet run


def load_model(path: str, sha256: str, device: str) -> tuple[torch.nn.Module, BaseCard]:
    """The base (QCNet or mmTransformer) in eval mode on ``device`` and its info, loaded once
    per process."""
    key = (sha256, device)
    if key not in _MODELS:
        model, info = load_frozen(path)
        _MODELS[key] = model.to(device), info
    return _MODELS[key]


def shard_store(root: str, split: str) -> ShardStore:
    key = (root, split)
    if key not in _SHARDS:
        _SHARDS[key] = ShardStore(root, split)
    return _SHARDS[key]


def resolve_device(device: str) -> str:
    """``auto`` -> cuda when this process sees a GPU, else cpu."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"--device {device} requested but this worker sees no GPU")
    return device


def field_shapes(variant: Variant, base: BaseCard, with_gt: bool) -> dict[str, tuple]:
    """Trailing shape of every field of a part (after its leading sample/row/scene axis)."""
    m, k, d = variant.num_frames, base.num_modes, base.feature_dim
    h = variant.eval_steps
    tm = base.config.t2m_steps if base.kind == QCNET else MMTRANS_POSE_STEPS
    shapes = {
        "mode_queries": (m, k, d), "frame_mask": (m,), "traj": (m, k, h, 2), "pi": (m, k),
        "gt": (h, 2), "gt_mask": (h,), "x_hist": (tm, d), "pos_hist": (tm, 2),
        "head_hist": (tm,), "mask_hist": (tm,), "scene": (), "target_nbr": (), "category": (),
        "nbr_offset": (), "pl_offset": (), "x_nbr": (d,), "pos_nbr": (2,), "head_nbr": (),
        "valid_nbr": (), "x_pl": (d,), "pos_pl": (2,), "orient_pl": (),
    }
    kept = set(stored_fields(base.kind)) | set(SCENE_FIELDS)
    return {k: v for k, v in shapes.items() if k in kept and (with_gt or k not in GT_FIELDS)}


def to_frame(points: np.ndarray, origin: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """City points [B, ..., 2] -> each row's agent frame (origin [B, 2], heading [B])."""
    shape = (-1,) + (1,) * (points.ndim - 2)
    cos, sin = np.cos(heading).reshape(shape), np.sin(heading).reshape(shape)
    d = points - origin.reshape(*shape, 2)
    return np.stack([d[..., 0] * cos + d[..., 1] * sin, -d[..., 0] * sin + d[..., 1] * cos], -1)


def from_frame(local: np.ndarray, origin: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Inverse of ``to_frame``."""
    shape = (-1,) + (1,) * (local.ndim - 2)
    cos, sin = np.cos(heading).reshape(shape), np.sin(heading).reshape(shape)
    x, y = local[..., 0], local[..., 1]
    return np.stack([x * cos - y * sin, x * sin + y * cos], -1) + origin.reshape(*shape, 2)


def prune_scene(pos_m: Tensor, target_rows: Tensor, pos_nbr: Tensor, pos_pl: Tensor,
                config: QCNetConfig) -> tuple[Tensor, Tensor]:
    """Neighbour and polygon rows of one scene that any of its targets can attend to.

    pos_m [B, 2] target positions, target_rows [B] their rows among the neighbours [N, 2],
    pos_pl [P, 2]. Returns sorted kept neighbour and polygon indices. The searches are the
    decoder's own (same float32 test, same cap, self excluded), without its validity and
    ``mask_dst`` filters, which it applies after the cap: invalid rows inside the radius
    still count towards the cap, so they are kept. A neighbour past one target's cap has a
    higher index than all of that target's kept ones, so keeping it for another target does
    not change the first target's edges: the pruned scene gives the decoder the same graph.
    """
    one = torch.zeros(pos_m.shape[0], dtype=torch.long)
    nbr, _ = radius_search(pos_m, one, pos_nbr, torch.zeros(pos_nbr.shape[0], dtype=torch.long),
                           1, config.a2m_radius, MAX_NEIGHBORS, exclude=target_rows)
    _, pl = radius_search(pos_pl, torch.zeros(pos_pl.shape[0], dtype=torch.long), pos_m, one,
                          1, config.pl2m_radius, MAX_NEIGHBORS)
    return torch.unique(nbr), torch.unique(pl)


def decode_targets(model: QCNet, batch: dict, scene: dict[str, Tensor],
                   scenes: Sequence[dict], targets: Sequence[np.ndarray] | None = None,
                   timing: Timing | None = None) -> tuple[DecoderInputs, dict[str, Tensor]]:
    """The decoder on a batch of windows and their scene encoding -> (decoder inputs of
    every agent, decoder outputs of every agent).

    ``targets`` (agent rows of each window) restricts the decoder's work to those agents
    (``DecoderInputs.select``: every neighbour and polygon stays a source); the other
    agents' outputs are zeros. The targets' outputs do not change: every decoder edge ends
    at one target, and the radius searches cap their candidates before the target filter.
    """
    start = time.perf_counter()
    inputs = DecoderInputs.from_scene(batch, scene, model.config)
    if targets is None:
        out = model.decoder.decode(inputs, model.decoder.build_graph(inputs))
    else:
        first = np.cumsum([0] + [int(s["agent__num_nodes"]) for s in scenes[:-1]])
        rows = torch.from_numpy(np.concatenate([f + r for f, r in zip(first, targets,
                                                                      strict=True)]))
        rows = rows.to(inputs.mask_dst.device)
        picked = inputs.select(rows)
        decoded = model.decoder.decode(picked, model.decoder.build_graph(picked))
        out = {}
        for key, value in decoded.items():
            out[key] = value.new_zeros(inputs.mask_dst.shape[0], *value.shape[1:])
            out[key][rows] = value
    if timing is not None:
        timing.decoder += time.perf_counter() - start
    return inputs, out


@torch.inference_mode()
def base_forward(model: QCNet, scenes: Sequence[dict], device: str,
                 targets: Sequence[np.ndarray] | None = None, timing: Timing | None = None
                 ) -> tuple[DecoderInputs, dict[str, Tensor]]:
    """The base forward (``QCNet.forward``) on a batch of windows, split where the decoder
    inputs can be read (``decode_targets``, which ``targets`` restricts); the encoder, which
    dominates the cost, runs on every agent."""
    timing = timing if timing is not None else Timing()
    batch = to_device(collate(scenes), device)
    start = time.perf_counter()
    x_pl = model.encoder.map_encoder(batch)
    timing.map += time.perf_counter() - start
    start = time.perf_counter()
    x_a = model.encoder.agent_encoder(batch, x_pl)
    timing.encoder += time.perf_counter() - start
    return decode_targets(model, batch, {"x_pl": x_pl, "x_a": x_a}, scenes, targets, timing)


@torch.inference_mode()
def shared_forward(model: QCNet, windows: Sequence[dict], device: str,
                   targets: Sequence[np.ndarray] | None = None, timing: Timing | None = None,
                   batch_edges: int | None = None
                   ) -> tuple[DecoderInputs, dict[str, Tensor]]:
    """``base_forward`` on one scenario's M frame windows, encoded together
    (``model.qcnet.frames.encode_frames``): the same outputs."""
    timing = timing if timing is not None else Timing()
    parts = FrameTiming()
    batch, scene = encode_frames(model, windows, device, parts, batch_edges)
    timing.map += parts.map
    timing.encoder += parts.union + parts.restart
    timing.restart += parts.restart
    return decode_targets(model, batch, scene, windows, targets, timing)


class PartBuilder:
    """Accumulates the samples of one part, scenario by scenario, in order.

    ``add(scenario_id, record)`` takes a scenario's M windows. The ``shared`` build runs
    them at once (``shared_forward``). The ``plain`` build queues them; a forward runs once
    the queue holds more than the next batch of ``model.qcnet.budget.plan_batches`` (at most
    ``batch_edges`` encoder edges and ``windows_per_batch`` windows; the rest at
    ``finish``). Either way the batches depend only on the part's scenarios and the budget,
    never on memory at run time, and so does every float.
    """

    def __init__(self, model: QCNet, variant: Variant, agents: str, with_gt: bool,
                 device: str, windows_per_batch: int | None,
                 on_batch: Callable[[list[dict]], None] | None = None,
                 batch_edges: int | None = None, build: str = "shared",
                 base: BaseCard | None = None):
        if build not in BUILDS:
            raise ValueError(f"build must be one of {BUILDS}, got {build!r}")
        self.build = build
        self.model, self.variant, self.config = model, variant, model.config
        # The base's shapes; a QCNet's follow from its own configuration.
        self.base = base or BaseCard.from_hparams(model.config.to_hparams(), "the base")
        self.num_modes, self.feature_dim = self.base.num_modes, self.base.feature_dim
        self.on_batch = on_batch  # called with each batch's windows before its forward
        self.categories = TARGET_CATEGORIES[agents]
        self.with_gt, self.device, self.windows_per_batch = with_gt, device, windows_per_batch
        self.batch_edges = batch_edges
        self.queue: list[tuple[_Scenario, int, dict]] = []
        self.costs: list[int] = []  # encoder edges of each queued window
        self.open: list[_Scenario] = []  # scenarios with windows still to run, in order
        self.samples: list[dict[str, np.ndarray]] = []
        self.scenes: list[dict[str, np.ndarray]] = []
        self.scenario_ids: list[str] = []  # per scene
        self.track_ids: list[str] = []  # per sample
        self.failures: list[dict] = []
        self.timing = Timing()

    #: What a sample and a scene keep of the latest frame beyond the mode fields.
    latest_sample_fields: tuple[str, ...] = ("x_hist", "pos_hist", "head_hist", "mask_hist",
                                             "target_nbr")
    scene_fields: tuple[str, ...] = (*NBR_FIELDS, *PL_FIELDS)

    # -- preparing ------------------------------------------------------------------------

    def add(self, scenario_id: str, record: ScenarioRecord) -> None:
        """Queue a scenario; a scenario whose windows cannot be prepared is recorded and skipped."""
        v = self.variant
        self.add_windows(scenario_id, lambda: [
            cut_window(record, v.num_historical_steps, v.num_future_steps, c)
            for c in v.frame_steps])

    def add_windows(self, scenario_id: str, cut: Callable[[], list[dict]]) -> None:
        """Queue the M windows ``cut()`` returns (``cut_window`` layout, oldest first)."""
        start = time.perf_counter()
        try:
            prepared = self._prepare(scenario_id, cut())
        except ValueError as err:  # a bad scenario (ScenarioError, cut_window) is skipped
            self.failures.append({"scenario_id": scenario_id, "stage": "prepare",
                                  "reason": f"{type(err).__name__}: {err}"})
            prepared = None
        if prepared is not None and prepared[0] is not None:
            job, windows = prepared
            job.pending = len(windows)
            self.open.append(job)
            self.queue.extend((job, f, w) for f, w in enumerate(windows))
            if self.build == "plain":
                self.costs.extend(window_edges(w, self.config) for w in windows)
        self.timing.prepare += time.perf_counter() - start
        if self.build == "shared":
            if self.queue:
                self._flush(len(self.queue))
            return
        while len(sizes := self._plan()) > 1:  # the first batch is final once one follows
            self._flush(sizes[0])

    def _plan(self) -> list[int]:
        return plan_batches(self.costs, self.batch_edges, self.windows_per_batch)

    def _prepare(self, scenario_id: str, windows: list[dict]
                 ) -> tuple[_Scenario | None, list[dict]]:
        v, t = self.variant, self.variant.num_historical_steps
        latest = windows[-1]
        horizon = v.horizon_slice(v.latest_step)
        predict = latest["agent__predict_mask"]
        wanted = np.isin(latest["agent__category"], self.categories) & predict.any(axis=1)
        if self.with_gt:
            gt_mask = predict[:, t:][:, horizon]
            wanted &= gt_mask.any(axis=1)
        rows = np.flatnonzero(wanted)
        if rows.size == 0:
            return None, []
        ids = [str(i) for i in latest["agent__id"][rows]]
        frame_rows = []
        for w in windows:
            index = {str(a): r for r, a in enumerate(w["agent__id"])}
            found = np.array([index.get(i, -1) for i in ids], dtype=np.int64)
            # A frame counts only where the base predicts the target (observed at its step).
            ok = found >= 0
            ok[ok] = w["agent__predict_mask"][found[ok]].any(axis=1)
            frame_rows.append(np.where(ok, found, -1))
        b, m, k = rows.size, v.num_frames, self.num_modes
        h, d = v.eval_steps, self.feature_dim
        gt = gt_mask_rows = None
        if self.with_gt:
            gt_mask_rows = gt_mask[rows]
            gt = latest["agent__position"][rows, t:, :2][:, horizon].astype(np.float64)
        job = _Scenario(
            scenario_id=scenario_id, track_id=ids,
            category=latest["agent__category"][rows].astype(np.uint8), rows=frame_rows,
            gt=gt, gt_mask=gt_mask_rows,
            queries=np.zeros((b, m, k, d), np.float32), loc=np.zeros((b, m, k, h, 2), np.float32),
            pi=np.zeros((b, m, k), np.float32), origin=np.zeros((b, m, 2), np.float64),
            heading=np.zeros((b, m), np.float64),
        )
        return job, windows

    # -- running --------------------------------------------------------------------------

    def _flush(self, count: int) -> None:
        batch, self.queue = self.queue[:count], self.queue[count:]
        self.costs = self.costs[count:]
        if self.on_batch is not None:
            self.on_batch([w for _, _, w in batch])
        start = time.perf_counter()
        windows = [w for _, _, w in batch]
        targets = [job.rows[f][job.rows[f] >= 0] for job, f, _ in batch]
        if self.build == "shared":  # one scenario's M windows
            inputs, out = shared_forward(self.model, windows, self.device, targets,
                                         self.timing, self.batch_edges)
        else:
            inputs, out = base_forward(self.model, windows, self.device, targets, self.timing)
        self.timing.forward += time.perf_counter() - start
        start = time.perf_counter()
        inputs = DecoderInputs(**{k: v.cpu() if isinstance(v, Tensor) else v
                                  for k, v in vars(inputs).items()})
        out = {k: out[k].float().cpu().numpy() for k in ("mode_queries", "pi", "loc_refine")}
        pos = inputs.pos_hist[:, -1].double().numpy()
        head = inputs.head_hist[:, -1].double().numpy()
        agent0 = pl0 = 0
        for job, f, window in batch:
            num_agents = int(window["agent__num_nodes"])
            num_pl = len(window["map_polygon__position"])
            rows = job.rows[f]
            g = agent0 + rows[rows >= 0]
            self._store(job, f, out["mode_queries"][g], out["pi"][g], out["loc_refine"][g],
                        pos[g], head[g])
            if f == self.variant.num_frames - 1:
                self._keep_latest(job, inputs, agent0, num_agents, pl0, num_pl)
            agent0 += num_agents
            pl0 += num_pl
        self._close_finished()
        self.timing.extract += time.perf_counter() - start

    def _store(self, job: _Scenario, f: int, queries: np.ndarray, pi: np.ndarray,
               loc: np.ndarray, origin: np.ndarray, heading: np.ndarray) -> None:
        """Frame ``f``'s outputs for the job's targets present there (in target order):
        queries [n, K, D], pi [n, K], loc [n, K, F, 2] in their frame at origin [n, 2],
        heading [n]; ``loc`` is cut to the frame's part of the evaluation interval."""
        sel = np.flatnonzero(job.rows[f] >= 0)
        step = self.variant.frame_steps[f]
        job.queries[sel, f] = queries
        job.pi[sel, f] = pi
        job.loc[sel, f] = loc[:, :, self.variant.horizon_slice(step)]
        job.origin[sel, f] = origin
        job.heading[sel, f] = heading
        job.pending -= 1

    def _close_finished(self) -> None:
        while self.open and self.open[0].pending == 0:
            self._close(self.open.pop(0))

    def _keep_latest(self, job: _Scenario, inputs: DecoderInputs, agent0: int, num_agents: int,
                     pl0: int, num_pl: int) -> None:
        """The latest frame's decoder inputs of the job's targets and their pruned scene."""
        rows = torch.from_numpy(job.rows[-1])  # every target is present at the latest frame
        g = agent0 + rows
        nbr = slice(agent0, agent0 + num_agents)
        pl = slice(pl0, pl0 + num_pl)
        keep_nbr, keep_pl = prune_scene(inputs.pos_hist[g, -1], rows, inputs.pos_nbr[nbr],
                                        inputs.pos_pl[pl], self.config)
        new_row = torch.full((num_agents,), -1, dtype=torch.long)
        new_row[keep_nbr] = torch.arange(keep_nbr.numel())
        kept = {
            "x_hist": inputs.x_hist[g], "pos_hist": inputs.pos_hist[g],
            "head_hist": inputs.head_hist[g], "mask_hist": inputs.mask_hist[g],
            "target_nbr": new_row[rows],
            "x_nbr": inputs.x_nbr[nbr][keep_nbr], "pos_nbr": inputs.pos_nbr[nbr][keep_nbr],
            "head_nbr": inputs.head_nbr[nbr][keep_nbr],
            "valid_nbr": inputs.valid_nbr[nbr][keep_nbr],
            "x_pl": inputs.x_pl[pl][keep_pl], "pos_pl": inputs.pos_pl[pl][keep_pl],
            "orient_pl": inputs.orient_pl[pl][keep_pl],
        }
        job.latest = {k: (v.float() if v.is_floating_point() else v).numpy()
                      for k, v in kept.items()}

    def _close(self, job: _Scenario) -> None:
        """All M frames of ``job`` ran: express them in the latest frame, append the samples."""
        frame_mask = np.stack([r >= 0 for r in job.rows], axis=1)  # [B, M]
        origin, heading = job.origin[:, -1], job.heading[:, -1]
        traj = np.zeros_like(job.loc)
        for f in range(self.variant.num_frames - 1):
            world = from_frame(job.loc[:, f].astype(np.float64), job.origin[:, f],
                               job.heading[:, f])
            traj[:, f] = to_frame(world, origin, heading)
        # The latest frame is already in its own frame: copied, so the decoder rerun from the
        # cache can be compared with it exactly.
        traj[:, -1] = job.loc[:, -1]
        traj[~frame_mask] = 0.0
        sample = {
            "mode_queries": np.where(frame_mask[:, :, None, None], job.queries, 0.0),
            "frame_mask": frame_mask, "traj": traj, "pi": np.where(frame_mask[:, :, None],
                                                                   job.pi, 0.0),
            "scene": np.full(len(job.track_id), len(self.scenes)), "category": job.category,
            **{k: job.latest[k] for k in self.latest_sample_fields},
        }
        if self.with_gt:
            local = to_frame(job.gt, origin, heading)
            sample["gt"] = np.where(job.gt_mask[..., None], local, 0.0)
            sample["gt_mask"] = job.gt_mask
        scene = {k: job.latest[k] for k in self.scene_fields}
        floats = [sample[k] for k in ("mode_queries", "traj", "pi", "x_hist") if k in sample]
        floats += [scene[k] for k in ("x_nbr", "x_pl") if k in scene]
        if not all(np.isfinite(a).all() for a in floats):
            self.failures.append({"scenario_id": job.scenario_id, "stage": "forward",
                                  "reason": "non-finite base outputs"})
            return
        self.samples.append(sample)
        self.scenes.append(scene)
        self.scenario_ids.append(job.scenario_id)
        self.track_ids.extend(job.track_id)

    def finish(self) -> dict[str, np.ndarray]:
        """Run what is queued; -> the part's arrays (``write_part`` casts to store dtypes)."""
        while self.queue:  # only the plain build leaves windows queued
            self._flush(self._plan()[0])
        shapes = field_shapes(self.variant, self.base, self.with_gt)
        arrays: dict[str, np.ndarray] = {}
        for key in SAMPLE_FIELDS:
            if key in shapes:
                arrays[key] = _stack([s[key] for s in self.samples], shapes[key])
        for key in self.scene_fields:
            arrays[key] = _stack([s[key] for s in self.scenes], shapes[key])
        for key, rows in (("nbr_offset", "valid_nbr"), ("pl_offset", "orient_pl")):
            counts = [len(s.get(rows, ())) for s in self.scenes]
            arrays[key] = np.concatenate([[0], np.cumsum(counts, dtype=np.int64)])
        return arrays


class MMTransPartBuilder(PartBuilder):
    """``PartBuilder`` for an mmTransformer base: per frame it keeps the targets' proposal
    features as the mode queries (``model.mmtrans.modes``), and nothing of the scene, since
    mmTrans's aggregation decoder reads the features alone. A scenario's M windows run as
    one batch (the ``shared`` build's rule; mmTrans has no other)."""

    latest_sample_fields = POSE_FIELDS
    scene_fields = ()

    def _flush(self, count: int) -> None:
        batch, self.queue = self.queue[:count], self.queue[count:]
        if self.on_batch is not None:
            self.on_batch([w for _, _, w in batch])
        start = time.perf_counter()
        windows = [w for _, _, w in batch]
        first = np.cumsum([0] + [int(w["agent__num_nodes"]) for w in windows[:-1]])
        rows = [f0 + job.rows[f][job.rows[f] >= 0] for f0, (job, f, _) in zip(first, batch,
                                                                                strict=True)]
        out = mode_features(self.model, collate(windows), torch.from_numpy(np.concatenate(rows)))
        out = [t.float().cpu().numpy() for t in out]
        self.timing.forward += time.perf_counter() - start
        start = time.perf_counter()
        ends = np.cumsum([len(r) for r in rows])
        t = self.variant.num_historical_steps
        for (job, f, window), a, b in zip(batch, ends - [len(r) for r in rows], ends,
                                          strict=True):
            features, trajectories, logits, origin, theta = (x[a:b] for x in out)
            self._store(job, f, features, logits, trajectories, origin, theta)
            if f == self.variant.num_frames - 1:  # every target is present at the latest frame
                steps = slice(t - MMTRANS_POSE_STEPS, t)
                job.latest = {"pos_hist": window["agent__position"][job.rows[f], steps, :2],
                              "head_hist": window["agent__heading"][job.rows[f], steps],
                              "mask_hist": window["agent__valid_mask"][job.rows[f], steps]}
        self._close_finished()
        self.timing.extract += time.perf_counter() - start


def part_builder(model: torch.nn.Module, base: BaseCard, *args, **kwargs) -> PartBuilder:
    """The builder of ``base``'s kind; ``args``/``kwargs`` are ``PartBuilder``'s after ``model``."""
    builder = MMTransPartBuilder if base.kind == MMTRANS else PartBuilder
    return builder(model, *args, base=base, **kwargs)


def _stack(parts: list[np.ndarray], trailing: tuple) -> np.ndarray:
    return np.concatenate(parts) if parts else np.zeros((0, *trailing))


def part_complete(path: Path) -> bool:
    """A part exists only once complete (renamed into place after its last write)."""
    return (path / "zarr.json").is_file()


def part_damage(path: Path) -> str | None:
    """Why the complete part at ``path`` does not decode, or None. Every array is read in
    full, which checks each chunk's CRC (``store.CHECKSUM``) and each shard index's."""
    try:
        for _, array in zarr.open_group(str(path), mode="r").arrays():
            array[...]
    except Exception as err:  # whatever stops the decode is the damage
        return f"{type(err).__name__}: {(str(err).strip().splitlines() or [''])[0]}"
    return None


def reuse_problem(path: Path) -> str | None:
    """Why the complete part at ``path`` must be built again, or None to reuse it: its files
    do not decode, or it recorded scenarios it could not read (their shards may be mended)."""
    damage = part_damage(path)
    if damage is not None:
        return f"damaged ({damage})"
    unread = [f for f in zarr.open_group(str(path), mode="r").attrs["failures"]
              if f["stage"] == "read"]
    if unread:
        return f"{len(unread)} scenarios it could not read, tried again"
    return None


def write_part(task: PartTask, arrays: dict[str, np.ndarray], attrs: dict) -> None:
    """Write all arrays and attrs under ``.tmp/``, then rename the part into ``parts/``.

    Chunks: ``task.sample_block`` samples for every per-sample array (aligned reads), about
    ``CHUNK_BYTES`` for the ragged ones; each array is one shard, written in one call.
    """
    tmp = Path(task.store) / ".tmp" / f"{task.name}-{uuid.uuid4().hex}"
    try:
        group = zarr.open_group(str(tmp), mode="w-", zarr_format=3)
        for key, data in arrays.items():
            data = data.astype(field_dtype(key, task.dtype), copy=False)
            if key in SAMPLE_FIELDS:
                rows = task.sample_block
            elif key in SCENE_FIELDS:
                rows = max(1, data.shape[0])
            else:
                rows = row_chunk(data[:1].nbytes if data.shape[0] else data.itemsize)
            write_array(group, key, data, rows)
        group.attrs.put({**attrs, "complete": True})
        try:
            os.replace(tmp, task.path)
        except OSError:
            if not part_complete(task.path):  # a duplicate attempt finished first: keep it
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def build_part(task: PartTask, on_batch: Callable[[list[dict]], None] | None = None) -> dict:
    """Compute and write one part unless it is complete; -> its summary (counts, failures).

    ``on_batch`` sees each forward batch's windows first (the benchmark times the plain base
    on them, interleaved with the cache's own forwards).
    """
    rebuilt = None
    if part_complete(task.path):
        rebuilt = reuse_problem(task.path)
        if rebuilt is None:
            attrs = zarr.open_group(str(task.path), mode="r").attrs.asdict()
            return {"index": task.index, "reused": True, "rebuilt": None, **_summary(attrs)}
        # Out of parts/ at once (a rename), so no reader or rerun sees it half removed.
        gone = Path(task.store) / ".tmp" / f"{task.name}-damaged-{uuid.uuid4().hex}"
        gone.parent.mkdir(parents=True, exist_ok=True)
        os.replace(task.path, gone)
        shutil.rmtree(gone, ignore_errors=True)
    if task.threads:
        torch.set_num_threads(task.threads)
    device = resolve_device(task.device)
    model, base = load_model(task.base_ckpt, task.base_sha256, device)
    shards = shard_store(task.shards, task.split)
    variant = get_variant(task.variant)
    builder = part_builder(model, base, variant, task.agents,
                           task.split != "test", device, task.windows_per_batch, on_batch,
                           task.batch_edges, task.build)
    for i in task.scenarios:
        sid = shards.scenario_ids[i]
        try:
            record = shards.record(i)
        except (ValueError, OSError) as err:  # an undecodable or unreadable record: skipped
            builder.failures.append({"scenario_id": sid, "stage": "read",
                                     "reason": f"{type(err).__name__}: {err}"})
            continue
        builder.add(sid, record)
    arrays = builder.finish()
    attrs = {
        "index": task.index,
        "planned": [shards.scenario_ids[i] for i in task.scenarios],
        "scenario_id": builder.scenario_ids,
        "track_id": builder.track_ids,
        "num_samples": len(builder.track_ids),
        "failures": builder.failures,
    }
    start = time.perf_counter()
    write_part(task, arrays, attrs)
    builder.timing.write = time.perf_counter() - start
    return {"index": task.index, "reused": False, "rebuilt": rebuilt, **_summary(attrs),
            "timing": builder.timing.as_dict()}


def _summary(attrs: dict) -> dict:
    return {"num_samples": attrs["num_samples"], "num_scenes": len(attrs["scenario_id"]),
            "num_planned": len(attrs["planned"]), "failures": attrs["failures"]}

"""Online streaming prediction with temporal ensembling (the paper's in-car setting).

``OnlinePredictor.step(frame)`` consumes one frame (all agents' states at one scenario step)
and returns, for the requested tracks, K trajectories and probabilities in world
coordinates. Per frame it runs the frozen base once (encoder and decoder), stores every
predicted track's refined mode queries in a ring buffer of the last M frames, and runs the
aggregation decoder on those M frames' queries (paper eq. 4-6).

State is kept in per-slot ring buffers (one slot per live track, W = T steps, indexed by
``step % W``): raw states, stream validity, the per-layer agent-encoder keys/values and
outputs (for incremental encoding) and the mode queries (``step % M``). A track without an
observation in the last T steps is evicted and its slot reused, so memory is bounded by the
number of tracks seen within any T-step window, however long the drive.

Semantics:

- A track is predicted at every frame where it is observed, from its first observation on
  (as the base's predict mask does: observed at the current step). Its aggregation uses the
  frames that exist: ``frame_mask`` is false for the M-window's frames where the track was
  not predicted, so ``add`` (eq. 4) sums only the existing frames' queries (no rescaling,
  exactly what the cache hands the decoder for a track missing from some frames) and
  ``mean`` averages them.
- Steps must increase. A skipped step is a missing observation of every track (as if the
  frame had been empty): the next step is then invalid for every track (validity needs the
  step before), and the skipped frame contributes no mode queries.
- ``encoding="incremental"`` encodes only the newest step per frame (see
  ``model.online.incremental``); ``"full"`` re-encodes the whole T-step window, map
  included, as the offline path does. They differ only where the full window's first-step
  rule (the window's first step is never valid) reaches into the decoder's receptive field.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from model.aggregation.decoder import AggregationDecoder
from model.errors import InputError
from model.online.incremental import (
    SENTINEL_XY,
    MapContext,
    StepInputs,
    encode_map,
    encode_step,
)
from model.qcnet.config import NUM_AGENT_TYPES
from model.qcnet.layers.attention_layer import SrcKV
from model.qcnet.modules.decoder import DecoderInputs
from model.qcnet.network import QCNet

Encoding = Literal["incremental", "full"]


class FrameError(InputError):
    """A frame the predictor refuses: it would otherwise give a silently wrong prediction."""


@dataclass
class Frame:
    """The agents' states at one scenario step, N agents (10 Hz steps, city coordinates)."""

    step: int
    track_id: Sequence[str]  # [N] unique
    agent_type: np.ndarray  # [N] int, index into the AV2 agent types
    position: np.ndarray  # [N, 2]
    heading: np.ndarray  # [N] rad
    velocity: np.ndarray  # [N, 2]


@dataclass
class Prediction:
    """Predictions of B tracks at one frame, in world coordinates.

    ``traj``/``prob`` are the temporally ensembled ones over the decoder's horizon (H steps
    from the step after the frame); without an aggregation decoder they are the base's.
    ``single_*`` are the base's own predictions of this frame (all F steps).
    """

    step: int
    track_id: list[str]
    traj: Tensor  # [B, K, H, 2] float64
    prob: Tensor  # [B, K]
    single_traj: Tensor  # [B, K, F, 2] float64
    single_prob: Tensor  # [B, K]
    num_frames: Tensor  # [B] frames aggregated (those of the last M where the track was seen)


def to_world(local: Tensor, origin: Tensor, heading: Tensor) -> Tensor:
    """[B, ..., 2] in the agents' frames (origin [B, 2], heading [B]) -> world coordinates.

    In float64: float32 city coordinates resolve only ~1e-4 m at 2 km.
    """
    local, origin, heading = local.double(), origin.double(), heading.double()
    shape = (-1,) + (1,) * (local.dim() - 2)
    cos, sin = heading.cos().view(shape), heading.sin().view(shape)
    x, y = local[..., 0], local[..., 1]
    world = torch.stack([x * cos - y * sin, x * sin + y * cos], dim=-1)
    return world + origin.view(*shape, 2)


class OnlinePredictor:
    """Frame-by-frame predictor around a frozen base and an (optional) aggregation decoder.

    Args:
        base: the frozen QCNet (eval mode).
        aggregator: the aggregation decoder (eval mode), or None for single-frame prediction.
        num_frames: M, the frames whose mode queries are aggregated.
        encoding: ``"incremental"`` or ``"full"`` (see the module docstring).
        device: where the models run and the state lives (default: the base's parameters');
            the models are moved there. Predictions come back on the CPU: the one copy to
            the host per frame, which also makes a frame's latency include the GPU's work.
    """

    def __init__(self, base: QCNet, aggregator: AggregationDecoder | None, num_frames: int = 10,
                 encoding: Encoding = "incremental", capacity: int = 64,
                 device: torch.device | str | None = None) -> None:
        if base.training or (aggregator is not None and aggregator.training):
            raise ValueError("the online predictor runs frozen models: put them in eval mode")
        if encoding not in ("incremental", "full"):
            raise ValueError(f"unknown encoding {encoding!r}; choose 'incremental' or 'full'")
        cfg = base.config
        if cfg.span >= cfg.num_historical_steps:
            raise ValueError("incremental encoding needs time_span < num_historical_steps")
        if aggregator is not None and aggregator.config.differences(cfg):
            raise ValueError("the aggregation decoder was built for another base configuration")
        self.device = torch.device(device) if device is not None else next(
            base.parameters()).device
        base.to(self.device)
        if aggregator is not None:
            aggregator.to(self.device)
        self.base, self.aggregator, self.encoding = base, aggregator, encoding
        self.config = cfg
        self.window = cfg.num_historical_steps  # W
        self.num_frames = num_frames  # M
        self.map: MapContext | None = None
        self.last_step: int | None = None
        self.slot_of: dict[str, int] = {}
        self.slot_id: list[str | None] = []
        self._allocate(capacity)

    # -- state ---------------------------------------------------------------------------

    def _allocate(self, capacity: int) -> None:
        """Grow every per-slot buffer to ``capacity`` slots (new slots empty)."""
        cfg, w, m = self.config, self.window, self.num_frames
        h, k = cfg.hidden_dim, cfg.num_modes
        heads, dim = cfg.num_heads, cfg.head_dim
        old = len(self.slot_id)
        shapes: dict[str, tuple[tuple[int, ...], torch.dtype]] = {
            "agent_type": ((), torch.long),
            "pos": ((w, 2), torch.float32), "head": ((w,), torch.float32),
            "vel": ((w, 2), torch.float32), "obs": ((w,), torch.bool),
            "valid": ((w,), torch.bool), "x_a": ((w, h), torch.float32),
            "queries": ((m, k, h), torch.float32), "qmask": ((m,), torch.bool),
        }
        for l_idx in range(cfg.num_agent_layers):
            shapes[f"k{l_idx}"] = ((w, heads, dim), torch.float32)
            shapes[f"v{l_idx}"] = ((w, heads, dim), torch.float32)
        for name, (shape, dtype) in shapes.items():
            fresh = torch.zeros((capacity - old, *shape), dtype=dtype, device=self.device)
            setattr(self, name, fresh if old == 0 else torch.cat([getattr(self, name), fresh]))
        self.slot_id.extend([None] * (capacity - old))

    @property
    def num_tracks(self) -> int:
        """Live tracks (observed within the last T steps)."""
        return len(self.slot_of)

    @property
    def capacity(self) -> int:
        return len(self.slot_id)

    def reset(self) -> None:
        """Forget every track and the clock (the map stays)."""
        self.slot_of.clear()
        self.slot_id = [None] * self.capacity
        self.obs.zero_()
        self.valid.zero_()
        self.qmask.zero_()
        self.last_step = None

    def set_map(self, features: Mapping[str, np.ndarray]) -> None:
        """Encode a map (``ScenarioRecord.map_features`` keys) once; call again when it changes.

        With incremental encoding, the cached agent features of a previous map are rebuilt
        from the stored raw history (the window's steps replayed through the encoder).
        """
        self.map = encode_map(self.base, features, self.device)
        if self.encoding == "incremental" and self.last_step is not None:
            first = self.last_step - self.window + 1
            for step in range(first, self.last_step + 1):
                self._encode_incremental(step, floor=first)

    def _col(self, step: int | Tensor) -> int | Tensor:
        return step % self.window

    # -- input checks ----------------------------------------------------------------------

    def _check(self, frame: Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Validate a frame -> (types [N], positions [N, 2], headings [N], velocities [N, 2])."""
        if self.map is None:
            raise FrameError("no map: call set_map before the first frame")
        if not isinstance(frame.step, int | np.integer):
            raise FrameError(f"frame step must be an integer, got {frame.step!r}")
        if self.last_step is not None and frame.step <= self.last_step:
            raise FrameError(f"step {frame.step} does not follow step {self.last_step}: "
                             "timestamps must increase")
        n = len(frame.track_id)
        types = np.asarray(frame.agent_type)
        pos = np.asarray(frame.position, dtype=np.float32)
        head = np.asarray(frame.heading, dtype=np.float32)
        vel = np.asarray(frame.velocity, dtype=np.float32)
        for name, arr, shape in (("agent_type", types, (n,)), ("position", pos, (n, 2)),
                                 ("heading", head, (n,)), ("velocity", vel, (n, 2))):
            if arr.shape != shape:
                raise FrameError(f"step {frame.step}: {name} has shape {arr.shape}, "
                                 f"expected {shape}")
        if len(set(frame.track_id)) != n:
            seen: set[str] = set()
            dup = next(t for t in frame.track_id if t in seen or seen.add(t))
            raise FrameError(f"step {frame.step}: duplicate track id {dup!r}")
        for name, arr in (("position", pos), ("heading", head), ("velocity", vel)):
            bad = ~np.isfinite(arr) if arr.ndim == 1 else ~np.isfinite(arr).all(axis=1)
            if bad.any():
                raise FrameError(f"step {frame.step}: non-finite {name} for track "
                                 f"{frame.track_id[int(np.flatnonzero(bad)[0])]!r}")
        if n and (types.min() < 0 or types.max() >= NUM_AGENT_TYPES):
            raise FrameError(f"step {frame.step}: agent types must lie in [0, {NUM_AGENT_TYPES})")
        return types.astype(np.int64), pos, head, vel

    # -- ingestion -----------------------------------------------------------------------

    def _ingest(self, frame: Frame) -> None:
        """Advance the clock to the frame, evict, write its states."""
        types, pos, head, vel = self._check(frame)
        step = int(frame.step)
        # Skipped steps (and the new one) start unobserved; stale buffer contents stay masked.
        first_new = step - self.window + 1 if self.last_step is None else self.last_step + 1
        for s in range(max(first_new, step - self.window + 1), step + 1):
            self.obs[:, self._col(s)] = False
            self.valid[:, self._col(s)] = False
        for s in range(max(first_new, step - self.num_frames + 1), step + 1):
            self.qmask[:, s % self.num_frames] = False
        self.last_step = step
        self._evict()
        dev = self.device
        slots = torch.tensor([self._slot(t) for t in frame.track_id], dtype=torch.long,
                             device=dev)
        col = self._col(step)
        self.agent_type[slots] = torch.from_numpy(types).to(dev)
        self.pos[slots, col] = torch.from_numpy(pos).to(dev)
        self.head[slots, col] = torch.from_numpy(head).to(dev)
        self.vel[slots, col] = torch.from_numpy(vel).to(dev)
        self.obs[slots, col] = True
        self.valid[slots, col] = self.obs[slots, self._col(step - 1)]

    def _evict(self) -> None:
        # One host copy for all slots: a per-track ``bool()`` is a GPU sync per track.
        alive = self.obs.any(dim=1).tolist()
        gone = [t for t, s in self.slot_of.items() if not alive[s]]
        for track in gone:
            self.slot_id[self.slot_of.pop(track)] = None

    def _slot(self, track: str) -> int:
        slot = self.slot_of.get(track)
        if slot is not None:
            return slot
        if len(self.slot_of) == self.capacity:
            self._allocate(2 * self.capacity)
        slot = self.slot_id.index(None)
        self.slot_of[track] = slot
        self.slot_id[slot] = track
        self.obs[slot] = False
        self.valid[slot] = False
        self.qmask[slot] = False
        return slot

    # -- encoding ------------------------------------------------------------------------

    def _masked(self, slots: Tensor, cols: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Raw states of ``slots`` at ring columns [S, C] (zero where unobserved)."""
        obs = self.obs[slots.unsqueeze(1), cols]
        pos = torch.where(obs.unsqueeze(-1), self.pos[slots.unsqueeze(1), cols], 0.0)
        head = torch.where(obs, self.head[slots.unsqueeze(1), cols], 0.0)
        vel = torch.where(obs.unsqueeze(-1), self.vel[slots.unsqueeze(1), cols], 0.0)
        return pos, head, vel, obs

    def _encode_incremental(self, step: int, floor: int | None = None) -> None:
        """Encode ``step`` for the tracks observed there and cache the result.

        Steps before ``floor`` are treated as unobserved (a cache rebuild's window start).
        """
        col = self._col(step)
        slots = self.obs[:, col].nonzero().view(-1)
        if not len(slots):
            return
        span = self.config.span
        lags = torch.arange(1, span + 1, device=self.device)
        cols = self._col(step - lags).view(1, -1).expand(len(slots), -1)
        pos_h, head_h, _, _ = self._masked(slots, cols)
        valid_h = self.valid[slots.unsqueeze(1), cols]
        valid = self.valid[slots, col]
        if floor is not None:
            valid_h = valid_h & (step - lags >= floor).view(1, -1)
            valid = valid & (step > floor)
        prev_col = self._col(step - 1)
        pos_prev = torch.where(self.obs[slots, prev_col].unsqueeze(-1), self.pos[slots, prev_col],
                               0.0)
        if floor is not None and step <= floor:
            pos_prev = torch.zeros_like(pos_prev)
        kv_hist = [SrcKV(getattr(self, f"k{l}")[slots.unsqueeze(1), cols],
                         getattr(self, f"v{l}")[slots.unsqueeze(1), cols])
                   for l in range(self.config.num_agent_layers)]
        inputs = StepInputs(
            pos=self.pos[slots, col], head=self.head[slots, col], vel=self.vel[slots, col],
            pos_prev=pos_prev, valid=valid, agent_type=self.agent_type[slots], pos_hist=pos_h,
            head_hist=head_h, valid_hist=valid_h, kv_hist=kv_hist)
        assert self.map is not None
        x_a, new_kv = encode_step(self.base.encoder.agent_encoder, self.map, inputs)
        self.x_a[slots, col] = x_a
        for l_idx, kv in enumerate(new_kv):
            getattr(self, f"k{l_idx}")[slots, col] = kv.k
            getattr(self, f"v{l_idx}")[slots, col] = kv.v

    def _window_cols(self, step: int, length: int) -> Tensor:
        """Ring columns of the ``length`` steps ending at ``step``, oldest first -> [length]."""
        return self._col(torch.arange(step - length + 1, step + 1, device=self.device))

    def _incremental_inputs(self, step: int, targets: Tensor) -> DecoderInputs:
        """Decoder inputs from the caches: targets are the tracks observed at ``step``."""
        cfg = self.config
        t2m = cfg.t2m_steps
        cols = self._window_cols(step, t2m).view(1, -1).expand(len(targets), -1)
        pos_h, head_h, _, _ = self._masked(targets, cols)
        mask_h = self.valid[targets.unsqueeze(1), cols]
        if t2m == self.window:
            mask_h[:, 0] = False  # the window's first step is never valid
        col = self._col(step)
        dev = self.device
        zeros = torch.zeros(len(targets), dtype=torch.long, device=dev)
        assert self.map is not None
        return DecoderInputs(
            x_hist=self.x_a[targets.unsqueeze(1), cols], pos_hist=pos_h, head_hist=head_h,
            mask_hist=mask_h, mask_dst=torch.ones(len(targets), dtype=torch.bool, device=dev),
            batch_target=zeros, x_nbr=self.x_a[targets, col], pos_nbr=pos_h[:, -1],
            head_nbr=head_h[:, -1], valid_nbr=self.valid[targets, col], batch_nbr=zeros,
            target_nbr=torch.arange(len(targets), device=dev), x_pl=self.map.x_pl,
            pos_pl=self.map.pos_pl, orient_pl=self.map.orient_pl,
            batch_pl=self.map.batch["map_polygon__batch"], num_scenes=1)

    def window_batch(self, step: int) -> tuple[dict, Tensor]:
        """The full T-step window ending at ``step`` as a model batch -> (batch, slots [A]).

        Agents are the live tracks (observed within the window) and two sentinels (the last
        rows, see ``SENTINEL_XY``); validity follows the window rule (first step never
        valid), unobserved steps are zero.
        """
        cols = self._window_cols(step, self.window)
        slots = torch.tensor(sorted(self.slot_of.values()), dtype=torch.long, device=self.device)
        grid = cols.view(1, -1).expand(len(slots), -1)
        pos, head, vel, obs = self._masked(slots, grid)
        # Two sentinel agents, always observed, beside the sentinel polygon (last rows).
        w = self.window
        sentinel = pos.new_full((2, w, 2), SENTINEL_XY)
        sentinel[1, :, 0] += 1.0
        pos = torch.cat([pos, sentinel])
        head = torch.cat([head, head.new_zeros(2, w)])
        vel = torch.cat([vel, vel.new_zeros(2, w, 2)])
        obs = torch.cat([obs, obs.new_ones(2, w)])
        valid = obs.clone()
        valid[:, 0] = False
        valid[:, 1:] &= obs[:, :-1]
        predict = obs[:, -1:].clone()
        predict[-2:] = False
        assert self.map is not None
        batch = {
            **self.map.batch,
            "agent__position": pos, "agent__heading": head, "agent__velocity": vel,
            "agent__valid_mask": valid,
            "agent__type": torch.cat([self.agent_type[slots], slots.new_zeros(2)]),
            "agent__predict_mask": predict,
            "agent__batch": torch.zeros(len(slots) + 2, dtype=torch.long, device=self.device),
        }
        return batch, slots

    def _full_inputs(self, step: int) -> tuple[DecoderInputs, Tensor]:
        """Full recomputation (map and agent encoders over the window) -> (inputs, slots)."""
        batch, slots = self.window_batch(step)
        # The whole encoder, map included, as the offline path runs it per window.
        scene = self.base.encoder(batch)
        inputs = DecoderInputs.from_scene(batch, scene, self.config)
        rows = batch["agent__predict_mask"][:, 0].nonzero().view(-1)
        return _select(inputs, rows), slots[rows]

    # -- prediction ----------------------------------------------------------------------

    @torch.no_grad()
    def observe(self, frame: Frame) -> None:
        """Consume a frame without predicting: its states enter the window (and, with
        incremental encoding, the caches), but it adds no mode queries.

        Filling the history before the first prediction skips the decoder; a later ensemble
        then has no query of this frame (its ``frame_mask`` entry is false).
        """
        self._ingest(frame)
        if self.encoding == "incremental" and frame.track_id:
            self._encode_incremental(int(frame.step))

    @torch.no_grad()
    def step(self, frame: Frame, tracks: Sequence[str] | None = None) -> Prediction:
        """Consume one frame and predict ``tracks`` (default: every track in the frame).

        Requested tracks must be in the frame (observed at its step).
        """
        tracks = list(frame.track_id) if tracks is None else list(tracks)
        present = set(frame.track_id)
        absent = [t for t in tracks if t not in present]
        if absent:
            raise FrameError(f"step {frame.step}: requested track {absent[0]!r} is not in the "
                             "frame")
        self._ingest(frame)  # validates before changing any state
        step = int(frame.step)
        if not frame.track_id:
            cfg, h = self.config, self.aggregator.horizon if self.aggregator else slice(None)
            k, f = cfg.num_modes, cfg.num_future_steps
            steps = len(range(f)[h])
            return Prediction(step, [], torch.zeros(0, k, steps, 2, dtype=torch.float64),
                              torch.zeros(0, k), torch.zeros(0, k, f, 2, dtype=torch.float64),
                              torch.zeros(0, k), torch.zeros(0, dtype=torch.long))
        if self.encoding == "incremental":
            self._encode_incremental(step)
            targets = self.obs[:, self._col(step)].nonzero().view(-1)
            inputs = self._incremental_inputs(step, targets)
        else:
            inputs, targets = self._full_inputs(step)
        decoder = self.base.decoder
        single = _decode(lambda x: decoder.decode(x, decoder.build_graph(x)), inputs)
        qcol = step % self.num_frames
        self.queries[targets, qcol] = single["mode_queries"]
        self.qmask[targets, qcol] = True

        row_of = {int(s): r for r, s in enumerate(targets.tolist())}
        rows = torch.tensor([row_of[self.slot_of[t]] for t in tracks], dtype=torch.long,
                            device=self.device)
        sub = _select(inputs, rows)
        origin, heading = sub.pos_hist[:, -1], sub.head_hist[:, -1]
        sel = targets[rows]
        qcols = torch.arange(step - self.num_frames + 1, step + 1,
                             device=self.device) % self.num_frames
        frame_mask = self.qmask[sel.unsqueeze(1), qcols.view(1, -1)]
        single_traj = to_world(single["loc_refine"][rows], origin, heading)
        single_prob = torch.softmax(single["pi"][rows], dim=-1)
        if self.aggregator is None:
            traj, prob = single_traj, single_prob
        else:
            queries = self.queries[sel.unsqueeze(1), qcols.view(1, -1)]
            aggregator = self.aggregator
            out = _decode(lambda x: aggregator.aggregate_decode(
                x, torch.cat([queries, queries.new_zeros(1, *queries.shape[1:])]),
                torch.cat([frame_mask, frame_mask.new_zeros(1, frame_mask.shape[1])])), sub)
            traj = to_world(out["loc_refine"], origin, heading)
            prob = torch.softmax(out["pi"], dim=-1)
        return Prediction(step=step, track_id=list(tracks), traj=traj.cpu(), prob=prob.cpu(),
                          single_traj=single_traj.cpu(), single_prob=single_prob.cpu(),
                          num_frames=frame_mask.sum(dim=1).cpu())


def _select(inputs: DecoderInputs, rows: Tensor) -> DecoderInputs:
    """Decoder inputs restricted to the target ``rows`` (neighbours unchanged)."""
    return dataclasses.replace(
        inputs, x_hist=inputs.x_hist[rows], pos_hist=inputs.pos_hist[rows],
        head_hist=inputs.head_hist[rows], mask_hist=inputs.mask_hist[rows],
        mask_dst=inputs.mask_dst[rows], batch_target=inputs.batch_target[rows],
        target_nbr=inputs.target_nbr[rows])


def _decode(run: Callable[[DecoderInputs], dict[str, Tensor]], inputs: DecoderInputs
            ) -> dict[str, Tensor]:
    """``run(inputs)`` with a sentinel target appended, its row dropped from the outputs.

    The sentinel target has a valid step, a neighbour and the map's sentinel polygon, all at
    ``SENTINEL_XY``: every decoder edge set is non-empty, and no edge touches a real target.
    """
    far = inputs.pos_hist.new_full((1, 2), SENTINEL_XY)
    dev = far.device
    one = torch.ones(1, dtype=torch.bool, device=dev)
    zero = torch.zeros(1, dtype=torch.long, device=dev)
    hist = inputs.mask_hist.shape[1]
    padded = DecoderInputs(
        x_hist=torch.cat([inputs.x_hist, inputs.x_hist.new_zeros(1, *inputs.x_hist.shape[1:])]),
        pos_hist=torch.cat([inputs.pos_hist, far.expand(hist, 2).unsqueeze(0)]),
        head_hist=torch.cat([inputs.head_hist, inputs.head_hist.new_zeros(1, hist)]),
        mask_hist=torch.cat([inputs.mask_hist,
                             (torch.arange(hist, device=dev) == hist - 1).view(1, -1)]),
        mask_dst=torch.cat([inputs.mask_dst, one]),
        batch_target=torch.cat([inputs.batch_target, zero]),
        x_nbr=torch.cat([inputs.x_nbr, inputs.x_nbr.new_zeros(1, inputs.x_nbr.shape[1])]),
        pos_nbr=torch.cat([inputs.pos_nbr, far + torch.tensor([[1.0, 0.0]], device=dev)]),
        head_nbr=torch.cat([inputs.head_nbr, inputs.head_nbr.new_zeros(1)]),
        valid_nbr=torch.cat([inputs.valid_nbr, one]),
        batch_nbr=torch.cat([inputs.batch_nbr, zero]),
        target_nbr=torch.cat([inputs.target_nbr, zero - 1]),
        x_pl=inputs.x_pl, pos_pl=inputs.pos_pl, orient_pl=inputs.orient_pl,
        batch_pl=inputs.batch_pl,
        num_scenes=inputs.num_scenes,
    )
    return {k: v[:-1] for k, v in run(padded).items()}

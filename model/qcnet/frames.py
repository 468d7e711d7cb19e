"""A scenario's M frames encoded together: the map once, each agent-step once.

Frame ``c``'s window holds steps ``c-T+1 .. c``, and the decoder reads the agent encoder's
output at the window's last ``t2m`` steps. The agent encoder is causal in time, and an
output at step ``t`` depends on the inputs at steps ``t - L*span .. t`` (``L`` layers of
temporal attention over ``span`` steps) and on the other agents and polygons at those steps.
Two windows give an agent-step the same output whenever both hold that whole receptive field,
with one exception: a window's first step is never valid (``cut_window``), so where the
encoder starts at a window's first step (``first_encoded_step`` 0, the ``full``
configurations), the output ``L*span`` steps later still sees it.

So ``encode_frames``:

- encodes the map once;
- encodes the union of the M windows (steps ``c_0-T+1 .. c_{M-1}``, ``T+M-1`` of them) once,
  from the oldest frame's first encoded step: the oldest frame's outputs, and every other
  frame's outputs whose receptive field lies past its own start, are read from it;
- for each later frame, computes again only the agent-steps whose value depends on where
  its window starts and that the decoder reads, directly or through a later layer
  (``restart_plan``): at the last layer the decoder's steps within the reach of the start
  (``restart_steps``: none for ``small``, one step for ``full`` at 50/60, eleven at 40/70),
  at each layer below only the steps those read that the start reaches too, every other
  input taken from the union's own layer outputs; the later frames batched in one forward.

The outputs then equal the M separate encoder forwards. One caveat: the union holds the
agents of all M windows, and the radius searches count agents that are invalid at a step
against their cap of ``MAX_NEIGHBORS`` before dropping them, so a scene with more tracks
than that cap could differ at the capped queries.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from model.qcnet.batch import collate, to_device
from model.qcnet.budget import plan_batches, window_edges
from model.qcnet.config import QCNetConfig
from model.qcnet.network import QCNet


def restart_steps(config: QCNetConfig) -> range:
    """Window steps, among those the decoder reads, whose encoder output depends on where
    the window starts (so a frame other than the oldest re-encodes them)."""
    first = config.first_encoded_step
    # The oldest step whose inputs are a window's own: its first encoded one, and when that
    # is the window's first step (never valid), the step after it too.
    own = first + (1 if first == 0 else 0)
    last = own + config.num_agent_layers * config.span - 1
    start = config.num_historical_steps - config.t2m_steps
    return range(start, min(last, config.num_historical_steps - 1) + 1)


def restart_plan(config: QCNetConfig) -> list[range]:
    """The window steps a frame other than the oldest computes itself, for the embeddings
    and then each agent layer (``num_agent_layers + 1`` ranges, empty where none).

    Layer ``l``'s output at step ``t`` depends on where the window starts when its
    receptive field ``t - l*span .. t`` reaches before the window's own first step; the
    last layer is needed at ``restart_steps``, and each layer below at the steps the one
    above reads (``span`` back in time, and the step itself) among those.
    """
    first, span = config.first_encoded_step, config.span
    own = first + (1 if first == 0 else 0)
    plan = [restart_steps(config)]
    for layer in range(config.num_agent_layers - 1, -1, -1):
        above = plan[0]
        reached = range(first, own + layer * span)
        start = max(above.start - span, reached.start)
        plan.insert(0, range(start, min(above.stop, reached.stop)) if len(above)
                    else range(0))
    return plan


def union_window(windows: Sequence[Mapping[str, np.ndarray]], num_historical_steps: int
                 ) -> dict[str, np.ndarray]:
    """The history of M consecutive frame windows (``cut_window`` layout, oldest first) as
    one window of ``T + M - 1`` steps ending at the latest frame's current step.

    Its agents are those of any window (each window's in order, then the next one's new
    ones); every step takes its values from a window that holds it, and its validity from a
    window where it is not the first step, so the union's only never-valid step is its first,
    as ``cut_window`` would cut it. It has no future steps (the encoder reads none).
    """
    T, frames = num_historical_steps, len(windows)
    steps = T + frames - 1
    ids = list(dict.fromkeys(str(i) for w in windows for i in w["agent__id"]))
    row = {track: r for r, track in enumerate(ids)}
    latest = windows[-1]
    union: dict[str, np.ndarray] = {}
    for key in ("agent__position", "agent__heading", "agent__velocity"):
        ref = latest[key]
        union[key] = np.zeros((len(ids), steps, *ref.shape[2:]), ref.dtype)
    valid = np.zeros((len(ids), steps), bool)
    agent_type = np.zeros(len(ids), latest["agent__type"].dtype)
    category = np.zeros(len(ids), latest["agent__category"].dtype)
    for offset, window in enumerate(windows):
        rows = np.array([row[str(i)] for i in window["agent__id"]], dtype=np.int64)
        for key in ("agent__position", "agent__heading", "agent__velocity"):
            union[key][rows, offset:offset + T] = window[key][:, :T]
        # Step 0 of a window is never valid there; the window before holds it otherwise.
        first = 0 if offset == 0 else 1
        valid[rows, offset + first:offset + T] = window["agent__valid_mask"][:, first:T]
        agent_type[rows] = window["agent__type"]
        category[rows] = window["agent__category"]
    union.update({
        "agent__num_nodes": np.array(len(ids)),
        "agent__av_index": np.array(-1),
        "agent__valid_mask": valid,
        "agent__predict_mask": np.zeros((len(ids), steps), bool),
        "agent__id": np.array(ids),
        "agent__type": agent_type,
        "agent__category": category,
    })
    union.update({k: v for k, v in latest.items() if not k.startswith("agent__")})
    return union


@dataclass
class FrameTiming:
    """Seconds spent per part of ``encode_frames`` (the benchmark's breakdown)."""

    map: float = 0.0
    union: float = 0.0
    restart: float = 0.0


def encode_frames(model: QCNet, windows: Sequence[dict], device: torch.device | str = "cpu",
                  timing: FrameTiming | None = None, batch_edges: int | None = None
                  ) -> tuple[dict, dict[str, Tensor]]:
    """The M consecutive frame windows of one scenario (``cut_window`` layout, oldest
    first) -> (the M windows collated on ``device``, their scene encoding).

    The scene encoding is what ``model.encoder`` gives the collated windows wherever the
    decoder reads it: ``x_pl`` [M*P, H] and, at each window's last ``t2m`` steps, ``x_a``
    [sum A, T, H] (earlier steps are zeros). The restarted prefixes are encoded in batches
    of at most ``batch_edges`` encoder edges (``model.qcnet.budget``; None: all in one).
    """
    timing = timing if timing is not None else FrameTiming()
    config = model.config
    T, t2m, frames = config.num_historical_steps, config.t2m_steps, len(windows)
    encoder = model.encoder
    union = union_window(windows, T)
    start = time.perf_counter()
    one = to_device(collate([union]), device)
    x_pl = encoder.map_encoder(one)
    timing.map += time.perf_counter() - start

    start = time.perf_counter()
    x_layers = encoder.agent_encoder(one, x_pl, history=T + frames - 1,
                                     first=config.first_encoded_step, every_layer=True)
    x_union = x_layers[-1]
    timing.union += time.perf_counter() - start

    batch = to_device(collate(list(windows)), device)
    row = {str(track): r for r, track in enumerate(union["agent__id"])}
    hist = slice(T - t2m, T)
    x_a = x_union.new_zeros(int(batch["agent__position"].shape[0]), T, x_union.shape[-1])
    first_agent = 0
    offsets, frame_rows = [], []
    for f, window in enumerate(windows):
        rows = torch.tensor([row[str(i)] for i in window["agent__id"]], dtype=torch.long,
                            device=x_union.device)
        frame_rows.append(rows)
        count = rows.numel()
        x_a[first_agent:first_agent + count, hist] = x_union[rows, f + T - t2m:f + T]
        offsets.append((first_agent, count))
        first_agent += count

    plan = restart_plan(config)
    restart = plan[-1]
    if frames > 1 and len(restart):
        start = time.perf_counter()
        first = config.first_encoded_step
        later = list(range(1, frames))
        costs = [window_edges(windows[f], config, restart.stop, first) for f in later]
        done = 0
        for size in plan_batches(costs, batch_edges):
            group = later[done:done + size]
            done += size
            prefix = to_device(collate([windows[f] for f in group]), device)
            # What each frame's window shares with the union: its agents' rows, its steps.
            known = [torch.cat([x[frame_rows[f], f:f + restart.stop] for f in group])
                     for x in x_layers]
            x_pre = encoder.agent_encoder.restart(prefix, x_pl.repeat(len(group), 1), known,
                                                  plan, history=restart.stop, first=first)
            row = 0
            for f in group:
                at, count = offsets[f]
                x_a[at:at + count, restart.start:restart.stop] = x_pre[
                    row:row + count, restart.start:restart.stop]
                row += count
        timing.restart += time.perf_counter() - start
    return batch, {"x_pl": x_pl.repeat(frames, 1), "x_a": x_a}

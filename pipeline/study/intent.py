"""Which scored agents changed their minds while the frames ran (study v4, issue 43).

A world of non-default parameters writes ``behaviour_<id>.json`` beside each scenario
(``pipeline.synth.writer``): per track id, its aborted lane change (the steps it spent on
it), its late decision (the step it settled on its exit) and its stop (the steps of its
halt), in recorded steps. An agent's intent *changed within the frames* when one of those
moments lies between the variant's oldest and latest frame: a stop's start or end, an abort's
start or its turning back (the middle of its span), a late decision's step.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from model.errors import InputError
from model.variant import Variant

EVENTS = ("stop", "abort", "late_decision")


def behaviour_index(world: Path) -> dict[str, Path]:
    """scenario id -> its ``behaviour_<id>.json`` under any split folder of ``world``."""
    found = {p.parent.name: p for p in world.glob("*/*/behaviour_*.json")}
    if not found:
        raise InputError(f"{world}: no behaviour_<id>.json under it (only a world of "
                         "non-default parameters records its agents' intent)")
    return found


def change_moments(kind: str, steps: Sequence[int]) -> list[int]:
    """The recorded steps at which an event of ``kind`` changes the agent's intent."""
    if kind == "abort":
        return [steps[0], (steps[0] + steps[1]) // 2]
    return list(steps)


def intent_flags(scenario_ids: Sequence[str], track_ids: Sequence[str],
                 index: Mapping[str, Path], variant: Variant) -> dict[str, np.ndarray]:
    """Per agent (bool [A]): ``changed`` (any event's moment within the frames), and for each
    event kind whether the agent has one at all (``<kind>``) and within the frames
    (``<kind>_in_frames``). ``index``: ``behaviour_index`` of the world; an agent of a
    scenario without a behaviour file has none."""
    first, last = variant.frame_steps[0], variant.latest_step
    flags = {name: np.zeros(len(scenario_ids), bool)
             for kind in EVENTS for name in (kind, f"{kind}_in_frames")}
    cached: dict[str, dict] = {}
    for i, (sid, tid) in enumerate(zip(scenario_ids, track_ids, strict=True)):
        if sid not in cached:
            cached[sid] = json.loads(index[sid].read_text()) if sid in index else {}
        for kind, steps in cached[sid].get(str(tid), {}).items():
            flags[kind][i] = True
            flags[f"{kind}_in_frames"][i] = any(first <= m <= last
                                                for m in change_moments(kind, steps))
    flags["changed"] = np.any([flags[f"{k}_in_frames"] for k in EVENTS], axis=0)
    return flags

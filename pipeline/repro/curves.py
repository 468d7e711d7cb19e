"""A study's training curves on ``select`` and v2's plateau rule, for its base and decoders:
``<out>/<variant>-curves.{json,md}``.

The rule (``docs/repro-v2.md``): two successive epochs each improve ``select`` minFDE6 by
less than 2% of the epoch before. A decoder reached its plateau if that happened before its
chosen epoch (``docs/repro-av1.md``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

from pipeline.files import atomic_write
from pipeline.train.command import epoch_curve

PLATEAU = 0.02


def plateau_epoch(curve: Sequence[float], tolerance: float = PLATEAU) -> int | None:
    """The first epoch ending two successive epochs that each improve on the epoch before by
    less than ``tolerance`` of it (``curve``: minFDE6 by epoch); None if no epoch does."""
    small = [curve[e - 1] - curve[e] < tolerance * curve[e - 1] for e in range(1, len(curve))]
    return next((e + 1 for e in range(1, len(small)) if small[e - 1] and small[e]), None)


def logged_curve(run: Path) -> list[float] | None:
    """``val_minFDE`` by epoch from a Lightning run folder's CSV logs (``epoch_curve``: a
    later version, a resumed sitting, overrides an earlier one's epochs); None if none."""
    return [row["val_minFDE"] for row in epoch_curve(run) if "val_minFDE" in row] or None


def start_figure(run: Path) -> float | None:
    """A decoder's ``select`` minFDE6 before its first step (train-agg's metrics.json), if
    its training recorded one."""
    metrics = run / "metrics.json"
    return json.loads(metrics.read_text()).get("val_minFDE_start") if metrics.is_file() else None


def summarise(curve: Sequence[float], start: float | None = None) -> dict:
    chosen = min(range(len(curve)), key=curve.__getitem__)
    return {"curve": list(curve), "start": start, "chosen_epoch": chosen, "chosen": curve[chosen],
            "plateau_epoch": plateau_epoch(curve),
            "plateaued_before_chosen": plateau_epoch(curve[:chosen + 1]) is not None}


def write_curves(out: Path, variant: str, base_metrics: Path, decoders: Mapping[str, Path]
                 ) -> Path | None:
    """Write the curves of the base (its ``metrics.json``'s ``per_epoch``) and of each
    decoder whose run folder has its logs; -> the Markdown's path. A bare machine, whose
    decoders were kept without their logs, keeps the curves an earlier sitting wrote."""
    path = out / f"{variant}-curves.json"
    logged = {name: curve for name, folder in decoders.items()
              if (curve := logged_curve(folder)) is not None}
    if not base_metrics.is_file() or (path.is_file() and len(logged) < len(decoders)):
        return path.with_suffix(".md") if path.is_file() else None
    base = [row["val_minFDE"] for row in json.loads(base_metrics.read_text())["per_epoch"]]
    figures = {"variant": variant, "rule": f"two successive epochs each improve select "
               f"minFDE6 by less than {PLATEAU:.0%}", "base": summarise(base),
               "decoders": {name: summarise(curve, start_figure(decoders[name]))
                            for name, curve in sorted(logged.items())}}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda tmp: tmp.write_text(json.dumps(figures, indent=1) + "\n"))
    md = path.with_suffix(".md")
    atomic_write(md, lambda tmp: tmp.write_text("\n".join(curves_markdown(figures)) + "\n"))
    return md


def curves_markdown(figures: dict) -> list[str]:
    def plateau(s: dict) -> str:
        return "not reached" if s["plateau_epoch"] is None else f"epoch {s['plateau_epoch']}"

    b = figures["base"]
    lines = [f"### Training curves on `select`, {figures['variant']}", "",
             f"Plateau rule: {figures['rule']}.", "",
             f"- Base: {len(b['curve'])} epochs, chosen epoch {b['chosen_epoch']} (minFDE6 "
             f"{b['chosen']:.3f} m); plateau {plateau(b)}. By epoch: "
             + ", ".join(f"{v:.3f}" for v in b["curve"]) + ".", "",
             "| decoder | epochs | before the first step | after epoch 0 | chosen epoch | "
             "chosen minFDE6 | last | plateau | plateaued before the chosen epoch |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, s in figures["decoders"].items():
        start = "-" if s["start"] is None else f"{s['start']:.3f}"
        lines.append(f"| `{name}` | {len(s['curve'])} | {start} | {s['curve'][0]:.3f} | "
                     f"{s['chosen_epoch']} | {s['chosen']:.3f} | {s['curve'][-1]:.3f} | "
                     f"{plateau(s)} | {'yes' if s['plateaued_before_chosen'] else 'no'} |")
    return lines

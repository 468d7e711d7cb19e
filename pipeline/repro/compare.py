"""``tempens compare-reports``: a fresh run's eval-val reports against committed ones, row by
row (``make demo-check``: is the committed demo report what a fresh clone prints?).

Every method's mean of every metric is compared: distances within ``--rel`` of the committed
figure (default 2%), miss rates within ``--mr-pp`` percentage points (default 1). On the
machine that wrote the committed report a fresh run is identical (same inputs, same seeds).
On another processor the vector units order float sums differently, and eight epochs of
decoder training carry those last-bit differences into the weights: a decoder's minFDE6
moves by a small fraction of itself, and a few agents near the 2 m threshold cross it (with
600 agents, 1 point of MR is 6 of them). What does not depend on floating point must agree
exactly: the base's sha256, the methods, the agents scored, the splits each checkpoint was
chosen on.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from model.errors import InputError, StageError
from pipeline.evaluate.report import METRIC_LABELS, named_split
from pipeline.files import atomic_write
from pipeline.options import spec_from_args

MISS_RATES = ("MR6",)


@dataclass(frozen=True)
class Tolerance:
    rel: float = 0.02  # distances: share of the committed figure
    mr_pp: float = 1.0  # miss rates: percentage points

    def allows(self, metric: str, committed: float, fresh: float) -> bool:
        if metric in MISS_RATES:
            return abs(fresh - committed) * 100 <= self.mr_pp
        return abs(fresh - committed) <= self.rel * abs(committed)


@dataclass(frozen=True)
class Row:
    """One figure of one report: the committed value, the fresh one, within tolerance?"""

    report: str
    method: str
    metric: str
    committed: float
    fresh: float
    ok: bool


@dataclass(frozen=True)
class CompareSpec:
    committed: Path
    fresh: Path
    rel: float = Tolerance.rel
    mr_pp: float = Tolerance.mr_pp
    out: Path | None = None  # default <fresh>/compare.json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--committed", type=Path, required=True,
                        help="folder of the committed eval-val reports (e.g. reports/demo)")
    parser.add_argument("--fresh", type=Path, required=True,
                        help="folder of a fresh run's reports, the same names")
    parser.add_argument("--rel", type=float, default=Tolerance.rel,
                        help="distances may differ by this share of the committed figure "
                             "(default 0.02)")
    parser.add_argument("--mr-pp", type=float, default=Tolerance.mr_pp,
                        help="miss rates may differ by this many percentage points (default 1)")
    parser.add_argument("--out", type=Path, default=None,
                        help="the comparison as JSON (default <fresh>/compare.json)")


def eval_reports(folder: Path) -> dict[str, dict[str, Any]]:
    """Every eval-val report (``*.json`` with per-method means) in ``folder``, by file name."""
    if not folder.is_dir():
        raise InputError(f"{folder}: no such folder of reports")
    reports = {}
    for path in sorted(folder.glob("*.json")):
        try:
            report = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise InputError(f"{path}: not JSON ({err})") from err
        if isinstance(report, dict) and "methods" in report:
            reports[path.name] = report
    if not reports:
        raise InputError(f"{folder}: no eval-val report (*.json with methods) in it")
    return reports


def exact_fields(report: dict[str, Any]) -> dict[str, Any]:
    """What a report holds that no floating point can move."""
    sel = report.get("selection", {})
    return {"base_sha256": report.get("base", {}).get("sha256"),
            "methods": sorted(report["methods"]),
            "num_scenarios_scored": report["num_scenarios_scored"],
            "split": report["dataset"]["split"],
            "selection": {"scored": (named_split(sel.get("scored")) or {}).get("split"),
                          "base": (named_split(sel.get("base")) or {}).get("split"),
                          "decoders": {n: (named_split(s) or {}).get("split")
                                       for n, s in sel.get("decoders", {}).items()}}}


def compare(committed: dict[str, dict], fresh: dict[str, dict], tol: Tolerance
            ) -> tuple[list[Row], list[str]]:
    """-> (every figure's row, what differs that must agree exactly)."""
    rows, mismatches = [], []
    for name, old in committed.items():
        new = fresh.get(name)
        if new is None:
            mismatches.append(f"{name}: not in the fresh run")
            continue
        a, b = exact_fields(old), exact_fields(new)
        mismatches += [f"{name}: {key} {a[key]!r} committed, {b[key]!r} fresh"
                       for key in a if a[key] != b[key]]
        for method, row in old["methods"].items():
            if method not in new["methods"]:
                continue  # named above
            for metric in METRIC_LABELS:
                c, f = row["means"][metric], new["methods"][method]["means"][metric]
                rows.append(Row(name, method, metric, c, f, tol.allows(metric, c, f)))
    return rows, mismatches


def markdown(rows: list[Row], tol: Tolerance) -> str:
    lines = [f"| report | method | metric | committed | fresh | difference | within "
             f"({100 * tol.rel:g}% / {tol.mr_pp:g} pp) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        scale, unit = (100, " pp") if r.metric in MISS_RATES else (1, "")
        lines.append(f"| {r.report} | `{r.method}` | {METRIC_LABELS[r.metric]} | "
                     f"{scale * r.committed:.3f} | {scale * r.fresh:.3f} | "
                     f"{scale * (r.fresh - r.committed):+.3f}{unit} | "
                     f"{'yes' if r.ok else '**no**'} |")
    return "\n".join(lines)


def compare_reports(spec: CompareSpec) -> Path:
    """Compare, print the table, write ``compare.json``; raise ``StageError`` when any figure
    is outside the tolerance or anything exact differs. -> the JSON's path."""
    tol = Tolerance(spec.rel, spec.mr_pp)
    committed, fresh = eval_reports(spec.committed), eval_reports(spec.fresh)
    rows, mismatches = compare(committed, fresh, tol)
    print(markdown(rows, tol))
    out = spec.out or spec.fresh / "compare.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out, lambda tmp: tmp.write_text(json.dumps(
        {"committed": str(spec.committed), "fresh": str(spec.fresh), "tolerance": asdict(tol),
         "mismatches": mismatches, "rows": [asdict(r) for r in rows]}, indent=1) + "\n"))
    bad = [r for r in rows if not r.ok]
    worst = max(rows, default=None,
                key=lambda r: abs(r.fresh - r.committed) / max(abs(r.committed), 1e-9))
    largest = "" if worst is None else (
        f" (largest relative difference: {worst.report} `{worst.method}` {worst.metric} "
        f"{worst.committed:.4f} -> {worst.fresh:.4f})")
    print(f"compare-reports: {len(committed)} reports, {len(rows)} figures, {len(bad)} outside "
          f"the tolerance, {len(mismatches)} exact fields differing{largest} -> {out}")
    if bad or mismatches:
        named = mismatches + [f"{r.report} {r.method} {r.metric} {r.committed:.4f} -> "
                              f"{r.fresh:.4f}" for r in bad]
        raise StageError(f"{spec.fresh} differs from {spec.committed}: " + "; ".join(named))
    return out


def run(args: argparse.Namespace) -> int:
    compare_reports(spec_from_args(CompareSpec, args))
    return 0

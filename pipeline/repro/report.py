"""The study's summary (``<out>/README.md`` and ``study.json``) from its stages' outputs:
each variant's eval-val report, its base's training metrics and the stage record."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

from model.checkpoint import sha256_file
from model.variant import get_variant
from pipeline.evaluate.report import METRIC_LABELS, diagnostics_markdown, split_label
from pipeline.files import shown_path
from pipeline.repro.command import elapsed
from pipeline.repro.profiles import REPO_ROOT, Profile, VariantRun
from pipeline.shards.layout import SELECT_SPLIT
from pipeline.study.stats import MDE_FACTOR, Z_975, reading
from pipeline.train.diagnose import SEED_SPREAD

PRIMARY = ("learned_add", "minFDE6")
SECONDARY = ("minADE6", "MR6", "brier_minFDE6", "minFDE1")
#: Protocol v2's decisive check: a base is in the paper's regime when the latest-only
#: control gains less than this share of minFDE6 over single_frame on the selection split.
DECISIVE_GAIN = 0.05
CONTROL = "latest_only_learned_add"


def decisive_check(report: dict[str, Any]) -> dict[str, Any]:
    """The decisive check from eval-val's report on the selection split."""
    means = {n: report["methods"][n]["means"]["minFDE6"] for n in ("single_frame", CONTROL)}
    gain = 1 - means[CONTROL] / means["single_frame"]
    return {**means, "split": report["dataset"]["split"], "gain": gain,
            "in_regime": gain < DECISIVE_GAIN}


#: docs/repro.md's rule: below this RMS the cross-attention branch counts as switched off.
CLOSED_GAIN_RMS = 0.05


def decision(diff: dict[str, float]) -> str:
    """The protocol's reading of a paired interval (negative is better), with its reason."""
    said = reading(diff["low"], diff["high"])
    if said == "improvement":
        return f"{said} (the whole 95% interval is below 0)"
    if said == "degradation":
        return f"{said} (the whole 95% interval is above 0)"
    # The bootstrap interval's half-width read as 1.96 standard errors.
    mde = MDE_FACTOR * (diff["high"] - diff["low"]) / 2 / Z_975
    return (f"{said} (the interval includes 0; the smallest effect this size detects with 80% "
            f"power is {mde:.3f} m)")


def _diff(d: dict[str, float], metric: str) -> str:
    if metric == "MR6":
        return (f"{100 * d['difference']:+.2f} pp [{100 * d['low']:+.2f}, "
                f"{100 * d['high']:+.2f}]")
    return (f"{d['difference']:+.3f} m ({100 * d['relative']:+.1f}%) "
            f"[{d['low']:+.3f}, {d['high']:+.3f}]")


def protocol_commit(protocol: str) -> str | None:
    """The commit that last changed the protocol (None outside a git checkout)."""
    try:
        out = subprocess.run(["git", "log", "-1", "--format=%h %cs", "--", protocol],
                             capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return out or None




def summarise_run(run: VariantRun, base: Path, out: Path, co_primary_control: bool = False
                  ) -> dict[str, Any] | None:
    """One variant's figures for the summary (``base``: the folder of its base.ckpt and
    training metrics.json), or None when its report does not exist yet. With
    ``co_primary_control`` the primary learned row minus its latest-only control is the
    second co-primary endpoint (protocol v2's (b))."""
    path = out / f"{run.variant}-val.json"
    if not path.is_file():
        return None
    report = json.loads(path.read_text())
    base_metrics = base / "metrics.json"
    check = out / f"{run.variant}-{SELECT_SPLIT}.json"
    diffs = report["paired_differences"]
    primary = diffs.get(PRIMARY[0], {}).get(PRIMARY[1])
    gains = report["diagnostics"]["gains"]
    contrast = report.get("contrasts", {}).get(PRIMARY[0]) if co_primary_control else None
    return {
        "variant": run.variant, "label": run.label, "report": str(path.with_suffix(".md")),
        "num_scored": report["num_scenarios_scored"], "selection": report["selection"],
        "primary": None if primary is None else {**primary, "decision": decision(primary)},
        "secondary": {m: diffs[PRIMARY[0]][m] for m in SECONDARY} if primary else {},
        "co_primary_control": None if contrast is None else {
            "control": contrast["control"], **contrast[PRIMARY[1]],
            "decision": decision(contrast[PRIMARY[1]])},
        "methods": {n: m["means"] for n, m in report["methods"].items()},
        "minFDE6_vs_baseline": {n: d["minFDE6"] for n, d in diffs.items()},
        "contrasts": report.get("contrasts", {}),
        "diagnostics": report["diagnostics"],
        "cross_attn_open": {n: g["attn_postnorm.weight"] >= CLOSED_GAIN_RMS
                            for n, g in gains.items()},
        "base_training": json.loads(base_metrics.read_text()) if base_metrics.is_file()
        else None,
        "base": {"path": shown_path(base / "base.ckpt", REPO_ROOT),
                 "sha256": sha256_file(base / "base.ckpt"),
                 "shipped": run.shipped is not None and run.shipped.path.parent == base},
        "figures": report["figures"],
        "decisive_check": decisive_check(json.loads(check.read_text())) if check.is_file()
        else None,
    }


def run_markdown(s: dict[str, Any], out: Path) -> list[str]:
    title = f"## Variant {s['variant']}" + (f" ({s['label']})" if s["label"] else "")
    sel = s["selection"]
    decoders = sorted({split_label(v) for v in sel["decoders"].values()})
    lines = [title, "", f"Full report with Tables I-III beside the paper's: "
             f"[{Path(s['report']).name}]({Path(s['report']).name}). {s['num_scored']} val "
             f"focal agents scored. Selection: the base on {split_label(sel['base'])}, the "
             f"decoders on {', '.join(decoders)}; scored on {split_label(sel['scored'])}.", ""]
    p, b = s["primary"], s.get("co_primary_control")
    if p is not None:
        lines += [("**Co-primary endpoint (a)**" if b else "**Primary endpoint**")
                  + " (minFDE6 of `learned_add` minus `single_frame`, paired "
                  f"bootstrap 95% interval): {_diff(p, 'minFDE6')}: {p['decision']}.", ""]
        if b is not None:
            lines += ["**Co-primary endpoint (b)** (minFDE6 of `learned_add` minus "
                      f"`{b['control']}`, the same decoder recipe fed the latest frame "
                      f"alone: what the earlier frames add): {_diff(b, 'minFDE6')}: "
                      f"{b['decision']}.", ""]
        lines += ["Secondary endpoints of `learned_add` against `single_frame`:", "",
                  "| Metric | difference [95% CI] |", "|---|---|"]
        lines += [f"| {METRIC_LABELS[m]} | {_diff(d, m)} |" for m, d in s["secondary"].items()]
        lines.append("")
    check = s.get("decisive_check")
    if check is not None:
        verdict = "in" if check["in_regime"] else "**not** in"
        lines += [f"**Decisive check** (on `{check['split']}`, before val): the latest-only "
                  f"control's minFDE6 is {check[CONTROL]:.3f} m against `single_frame`'s "
                  f"{check['single_frame']:.3f} m, a gain of {100 * check['gain']:.1f}% (the "
                  f"bound: {100 * DECISIVE_GAIN:.0f}%): the base is {verdict} the paper's "
                  "regime."
                  + ("" if check["in_regime"] else
                     " A decoder retrained on its frozen queries gains without any earlier "
                     "frame, so `learned_add` minus `single_frame` measures that training "
                     "together with the frames; minus the latest-only control, the frames "
                     "alone."), ""]
    lines += ["| Method | minADE6 | minFDE6 | MR6 | b-minFDE6 | minFDE1 | minFDE6 vs "
              "single frame [95% CI] |", "|---|---|---|---|---|---|---|"]
    for name, m in s["methods"].items():
        d = s["minFDE6_vs_baseline"].get(name)
        lines.append(f"| `{name}` | {m['minADE6']:.3f} | {m['minFDE6']:.3f} | "
                     f"{100 * m['MR6']:.2f}% | {m['brier_minFDE6']:.3f} | {m['minFDE1']:.3f} | "
                     + (_diff(d, "minFDE6") if d else "-") + " |")
    lines.append("")
    for name, c in s["contrasts"].items():
        if b is not None and name == PRIMARY[0]:
            continue  # reported above as endpoint (b)
        lines += [f"The frames against the decoder's extra training (exploratory, "
                  f"`docs/repro.md` amendment): `{name}` minus `{c['control']}` (the same "
                  f"recipe fed the latest frame alone), minFDE6 {_diff(c['minFDE6'], 'minFDE6')}, "
                  f"MR6 {_diff(c['MR6'], 'MR6')}.", ""]
    base = s["base_training"]
    if base is not None:
        steps = get_variant(s["variant"]).num_future_steps
        lines += [f"Base training: {training_time(base)}; on {split_label(sel['base'])} "
                  f"(all {steps} "
                  f"predicted steps) the chosen epoch's minFDE6 is "
                  f"{base.get('best_val_minFDE', float('nan')):.3f} m, the last epoch's "
                  f"{base.get('val_minFDE', float('nan')):.3f} m against "
                  f"{base.get('val_cv_minFDE', float('nan')):.3f} m for constant velocity.", ""]
    shipped = "the shipped base" if s["base"]["shipped"] else "a base trained by this run"
    lines += [f"Base: {shipped}, `{s['base']['path']}`, sha256 `{s['base']['sha256']}`.", ""]
    lines += [line.replace("## ", "### ") for line in diagnostics_markdown(s["diagnostics"])]
    for name, is_open in s["cross_attn_open"].items():
        rms = s["diagnostics"]["gains"][name]["attn_postnorm.weight"]
        lines.append(f"- `{name}`: the attention branch is "
                     + ("open" if is_open else "**switched off**")
                     + f" by the protocol's rule (attention post-norm gain RMS {rms:.4f} "
                     + (">=" if is_open else "<") + f" {CLOSED_GAIN_RMS}).")
    lines.append("")
    lines += [f"![{Path(f).stem}]({Path(f).relative_to(out).as_posix()})"
              for f in s["figures"] if Path(f).is_relative_to(out)]
    return lines + [""]


def training_time(metrics: dict) -> str:
    """How long the base trained, from its ``metrics.json``: over all sittings when its
    checkpoints carried the count, else its last sitting's."""
    if "train_s" not in metrics:
        return f"{metrics['wall_s'] / 60:.0f} min (its last sitting)"
    counted = "" if metrics["timed_from_epoch"] == 0 else \
        f" (from epoch {metrics['timed_from_epoch']} on; earlier epochs were not timed)"
    return f"{metrics['train_s'] / 60:.0f} min{counted}"


def seed_markdown(path: Path) -> list[str]:
    """The seed table (``repro --seeds``: ``diagnose-base --runs``), if it has been run."""
    if not path.is_file():
        return []
    table = json.loads(path.read_text())
    lines = [f"## Seed table of the base recipe ({table['variant']})", "",
             f"Each seed's chosen base on `{table['split']}` (`diagnose-base`, "
             f"[{path.name}]({path.name})).", "",
             "| run | minFDE6 | MR6 | minFDE1 | ratio | effective modes | flagged |",
             "|---|---|---|---|---|---|---|"]
    for run in table["runs"]:
        f = table["bases"][str(Path(run) / "base.ckpt")]
        lines.append(f"| `{Path(run).name}` | {f['minFDE']:.3f} | {f['MR']:.3f} | "
                     f"{f['minFDE1']:.3f} | "
                     f"{f['fde6_over_fde1']:.2f} | {f['effective_modes']:.2f} | "
                     f"{'yes' if f['collapsed'] else 'no'} |")
    v = table["seeds"]
    lines += ["", f"minFDE6 spread {100 * v['minFDE6_spread']:.1f}% (rule: at most "
              f"{100 * SEED_SPREAD:.0f}%), {v['flagged']} flagged: the recipe is "
              + ("robust." if v["robust"] else "**not** robust."), ""]
    return lines


def reported_stages(out: Path) -> dict[str, dict]:
    """The stage times ``<out>/study.json`` reported, or none before the first summary."""
    path = out / "study.json"
    return json.loads(path.read_text()).get("stages", {}) if path.is_file() else {}


def write_study(profile: Profile, work: Path, out: Path, runs: list[VariantRun],
                bases: dict[str, Path], record: dict[str, dict]) -> Path:
    """Write ``<out>/README.md`` and ``<out>/study.json`` (``bases``: each variant's base
    folder; ``record``: the stage times to report); -> the Markdown's path."""
    summaries = [s for run in runs if (s := summarise_run(
        run, bases[run.variant], out, profile.co_primary_control)) is not None]
    commit = protocol_commit(profile.protocol)
    study = {"profile": profile.name, "protocol": profile.protocol, "protocol_commit": commit,
             "world": {"seed": profile.world_seed, "train": profile.train, "val": profile.val,
                       "select_fraction": profile.select_fraction},
             "runs": summaries, "stages": record}
    lines = [f"# {profile.title} ({profile.name} profile)", "",
             f"Protocol: [{profile.protocol}](../../{profile.protocol})"
             + (f" (last changed in {commit})" if commit else "") + ". World: synthetic, "
             f"seed {profile.world_seed}, {profile.train} train scenarios of which "
             f"{profile.select_fraction:.0%} carved into `select` (checkpoint selection), "
             f"{profile.val} val (scored). Distances in metres.", ""]
    for s in summaries:
        lines += run_markdown(s, out)
    for run in runs:
        lines += seed_markdown(out / f"seeds-{run.variant}.json")
    lines += ["## Wall time per stage", "", "| Stage | minutes |", "|---|---|"]
    lines += [f"| {name} | {r['wall_s'] / 60:.1f} |" for name, r in record.items()]
    lines += [f"| total (stages run side by side counted once) | {elapsed(record) / 60:.1f} |",
              ""]
    out.mkdir(parents=True, exist_ok=True)
    (out / "study.json").write_text(json.dumps(study, indent=2) + "\n")
    md = out / profile.summary
    md.write_text("\n".join(lines))
    return md

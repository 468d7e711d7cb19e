"""Study v3's tables in markdown, from ``eval-study``'s summary (every figure is the JSON's)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pipeline.study.stats import reading


def _diff(d: Mapping[str, float], base: float) -> str:
    return (f"{d['difference']:+.3f} [{d['low']:+.3f}, {d['high']:+.3f}] "
            f"({100 * d['difference'] / base:+.1f}%)")


def _mde(d: Mapping[str, float], base: float) -> str:
    return f"{d['mde']:.3f} ({100 * d['mde'] / base:.1f}%)"


def _block(title: str, part: Mapping[str, Any]) -> list[str]:
    base = part["single_frame"]["minFDE6"]
    lines = [f"### {title}: {part['agents']} agents of {part['scenarios']} scenarios",
             "",
             f"`single_frame` minFDE6 {base:.3f} m, MR6 {100 * part['single_frame']['MR6']:.2f}%;"
             f" 1% of it, the MDE the protocol asks of (b): {part['mde_target']:.3f} m.",
             "",
             "| arm | seeds | TempEns minFDE6 | control minFDE6 | (b) TempEns - control, m "
             "[95%] | reading | MDE80, m | MDE80 seeds fixed | seed SD of (b) | design "
             "effect | (a) TempEns - single_frame [95%] |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for arm, row in part["arms"].items():
        b, a = row["b"], row["a"]
        seed_sd = "n/a (1 seed)" if b["seeds"] < 2 else f"{b['seed_sd']:.3f}"
        said = reading(b["low"], b["high"])
        lines.append(
            f"| `{arm}` | {b['seeds']} | {row['tempens']['minFDE6']:.3f} | "
            f"{row['control']['minFDE6']:.3f} | {_diff(b, base)} | {said} | "
            f"{_mde(b, base)} | {b['mde_val']:.3f} | {seed_sd} | {b['design_effect']:.2f} | "
            f"{_diff(a, base)} |")
    return lines


def _per_seed(part: Mapping[str, Any]) -> list[str]:
    lines = ["| arm | seed | (b), m [95%, this seed's decoders fixed] |", "|---|---|---|"]
    for arm, row in part["arms"].items():
        b = row["b"]
        for seed, d, lo, hi in zip(row["seeds"], b["per_seed"], b["per_seed_low"],
                                   b["per_seed_high"], strict=True):
            lines.append(f"| `{arm}` | {seed} | {d:+.3f} [{lo:+.3f}, {hi:+.3f}] |")
    return lines


def _frames(part: Mapping[str, Any], frames: list[int]) -> list[str]:
    head = " | ".join(f"m={m}" for m in frames)
    lines = [f"| arm | {head} |", "|---|" + "---|" * len(frames)]
    for arm, row in part["arms"].items():
        cells = []
        for m in frames:
            at = row["frames"][str(m)]
            d = at["vs_all_frames"]
            cells.append(f"{at['minFDE6']:.3f}" if m == frames[-1] else
                         f"{at['minFDE6']:.3f} ({d['difference']:+.3f} [{d['low']:+.3f}, "
                         f"{d['high']:+.3f}])")
        lines.append(f"| `{arm}` | " + " | ".join(cells) + " |")
    return lines


def _intent(split: Mapping[str, Any]) -> list[str]:
    """How often each behaviour fires, and the endpoints split by intent change."""
    rates = split["rates"]
    lines = ["### Intent changed within the frames (the world's behaviour files)", "",
             "| behaviour | agents with one | within the frames |", "|---|---|---|"]
    lines += [f"| {kind} | {100 * rates[kind]:.1f}% | {100 * rates[kind + '_in_frames']:.1f}% |"
              for kind in ("stop", "abort", "late_decision")]
    lines += ["", f"Any of them within the frames: {100 * rates['changed']:.1f}% of the "
                  f"scored agents ({split['changed_agents']}).", ""]
    for name, title in (("changed", "Intent changed within the frames"),
                        ("unchanged", "Intent unchanged within the frames")):
        if name in split:
            lines += _block(title, split[name]) + [""]
    return lines


def study_markdown(summary: Mapping[str, Any]) -> str:
    """The report of one variant's arms on one split."""
    frames = summary["frames"]
    study = summary.get("study", "v3")  # reports written before study AV1 name none
    lines = [f"## Study {study}, {summary['variant']} on `{summary['split']}`", "",
             f"- Base: `{summary['base']['path']}` (sha256 `{summary['base']['sha256'][:12]}...`)",
             f"- Cache: `{summary['cache']}` (shards `{summary['shard_fingerprint'][:8]}...`)",
             "- Intervals: the seed-averaged difference +- 1.96 se, se^2 = the cluster "
             "bootstrap's (scenarios resampled, "
             f"{summary['n_resamples']} resamples) + the seeds' variance / seeds; MDE80 = "
             "2.80 se.",
             f"- Lowest TempEns minFDE6 on this split: `{summary['choice']}`" + (
                 " (on `select`, the split study v3 chooses its frame-dropout arm on, this "
                 "is the choice)" if study == "v3" else ""),
             ""]
    lines += _block("Every scored agent", summary["scored"]) + [""]
    if summary["focal"]["agents"] != summary["scored"]["agents"]:  # AV1 scores one a scene
        lines += _block("Focal agents only (v2's rows)", summary["focal"]) + [""]
    if "intent" in summary:
        lines += _intent(summary["intent"])
    lines += ["### Each seed, every scored agent", ""] + _per_seed(summary["scored"]) + [""]
    lines += [f"### Frames used at inference: minFDE6 with only the latest m valid "
              f"(difference from m={frames[-1]} [95%]), every scored agent", ""]
    lines += _frames(summary["scored"], frames) + [""]
    return "\n".join(lines)

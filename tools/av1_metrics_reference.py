"""Write the AV1 metrics fixture from the public reference (argoverse/argoverse-api).

The reference is ``get_displacement_errors_and_miss_rate`` in
``argoverse/evaluation/eval_forecasting.py``. Its code never enters this repository: point
``--reference`` at a scratch export of the three files it needs, e.g.

    git --git-dir=/work/.mirror/argoverse+argoverse-api/repo archive HEAD \\
        argoverse/__init__.py argoverse/evaluation/__init__.py \\
        argoverse/evaluation/eval_forecasting.py | tar -x -C /tmp/av1-ref

The module imports ``argoverse.map_representation.map_api.ArgoverseMap`` at module level, for
the drivable-area metric only (its map API needs the map files and more packages). The script
writes an import-only stand-in for it into the scratch export
(``<reference>/argoverse/map_representation/``, marked as a shim; it raises if instantiated)
and refuses to overwrite a real one. Nothing of the displacement metrics is shimmed.

The script builds deterministic inputs (seeded random trajectories around random ground truth
at several scales, four kinds of probabilities, and hand-made edge cases), runs the reference
on them with several ``max_guesses`` / ``horizon`` / ``miss_threshold`` settings, and writes

* ``cases.npz``: the inputs (float64);
* ``expected.json``: for every run, the reference's means over all sequences and its value
  for each sequence alone (the reference called on a one-sequence dict);
* ``README.md``: provenance.

    .venv/bin/python tools/av1_metrics_reference.py --reference /tmp/av1-ref \\
        --git-dir /work/.mirror/argoverse+argoverse-api/repo --out tests/fixtures/av1-metrics
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import sys
from pathlib import Path

import numpy as np
from provenance import git_head  # tools/, beside this script

from model.checkpoint import sha256_file

SEED = 20261219
REFERENCE_FILE = "argoverse/evaluation/eval_forecasting.py"
SHIM_MARKER = "# tempens shim"
SHIMS = {
    "argoverse/map_representation/__init__.py": f"{SHIM_MARKER}\n",
    "argoverse/map_representation/map_api.py": (
        f"{SHIM_MARKER}: import-only stand-in; the displacement metrics never build a map.\n"
        "class ArgoverseMap:\n"
        "    def __init__(self, *args, **kwargs):\n"
        "        raise NotImplementedError('tempens shim: the AV1 map API is not available')\n"
    ),
}
B, K, H = 50, 6, 30
#: Per-sequence noise scales (m), cycled over the random sequences: hits and misses at 2 m.
SCALES = (0.1, 0.3, 0.6, 1.0, 1.5, 2.5, 4.0, 8.0)


# ---------------------------------------------------------------------------------------
# Inputs
# ---------------------------------------------------------------------------------------


def random_cases(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """``random_*``: B sequences of K guesses around a curving ground truth (10 Hz)."""
    dt = 0.1
    speed = rng.uniform(0.0, 15.0, size=(B, 1))
    heading = rng.uniform(-np.pi, np.pi, size=(B, 1)) + np.cumsum(
        np.broadcast_to(rng.uniform(-0.3, 0.3, size=(B, 1)) * dt, (B, H)), axis=1)
    step = speed[..., None] * dt * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    gt = rng.uniform(-1000.0, 1000.0, size=(B, 1, 2)) + np.cumsum(step, axis=1)

    scale = np.array([SCALES[b % len(SCALES)] for b in range(B)])[:, None, None, None]
    ramp = (np.arange(1, H + 1) / H)[None, None, :, None]
    bias = rng.normal(size=(B, K, 1, 2)) * scale * ramp
    wobble = np.cumsum(rng.normal(size=(B, K, H, 2)), axis=2) * scale * 0.15
    traj = gt[:, None] + bias + wobble

    fde = np.linalg.norm(traj[:, :, -1] - gt[:, None, -1], axis=-1)
    best = fde.argmin(axis=1)
    logits = rng.normal(scale=1.5, size=(B, K))
    softmax = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
    raw = rng.uniform(0.05, 3.0, size=(B, K))  # scores that need normalising
    # The closest guess made (near-)improbable, to reach the reference's 0.05 floor in p-min*;
    # the rows then no longer sum to 1 and the reference renormalises them.
    clip = softmax.copy()
    for b in range(B):
        clip[b, best[b]] = (1e-9, 0.0 if b % 8 == 1 else 0.01, 0.04, clip[b, best[b]])[b % 4]
    tied = rng.choice([0.1, 0.2, 0.3], size=(B, K))  # ties: the stable sort decides pruning
    return {"random_trajectories": traj, "random_gt": gt, "random_prob_softmax": softmax,
            "random_prob_raw": raw, "random_prob_clip": clip, "random_prob_tied": tied}


def edge_cases() -> dict[str, np.ndarray]:
    """``edge_*``: hand-made sequences on a straight ground truth with exact coordinates.

    0. FDE tie: guesses 1 (offset (1, 0), ADE 1) and 3 (ramp to (0, -1), ADE 0.5) both end
       1 m away; without probabilities the first (1) counts, with them guess 3 is ranked first.
    1. A guess exactly 2 m away at the end (not a miss: the reference's ``>``); equal
       probabilities (stable ranking).
    2. A guess 2 m + 1e-9 away (a miss).
    3. The ground truth itself as guess 0, with probability 0 (``-log`` of 0, floored).
    4. The closest guess with probability 1e-12.
    5. Tied probabilities [0.3, 0.3, 0.3, ...]: max_guesses 1 / 2 / 6 pick guess 0 / 1 / 2.
    6. Unnormalised scores [50, 30, 20, 0, 0, 0].
    """
    n = 7
    t = np.arange(H, dtype=np.float64)
    gt = np.broadcast_to(np.stack([10.0 + t, np.full(H, 5.0)], axis=-1), (n, H, 2)).copy()
    traj = np.repeat(gt[:, None], K, axis=1)
    for k in range(K):  # far by default, each guess at its own distance
        traj[:, k, :, 1] += 10.0 + k
    ramp = t / (H - 1)

    def put(b: int, k: int, dx, dy) -> None:
        traj[b, k, :, 0] = gt[b, :, 0] + dx
        traj[b, k, :, 1] = gt[b, :, 1] + dy

    put(0, 1, 1.0, 0.0)
    put(0, 3, 0.0, -ramp)
    put(1, 2, 2.0, 0.0)
    put(2, 4, 2.0 + 1e-9, 0.0)
    put(3, 0, 0.0, 0.0)
    put(4, 5, 0.1 * np.sin(t), 0.1 * ramp)
    put(5, 0, 1.5, 0.0)
    put(5, 1, 0.5, 0.0)
    put(5, 2, 0.2, 0.0)
    put(6, 2, 0.3 * ramp, 0.4 * ramp)
    prob = np.array([
        [0.1, 0.2, 0.1, 0.4, 0.1, 0.1],
        [1.0, 1.0, 1.0, 1.0, 1.0, 1.0],
        [0.1, 0.1, 0.2, 0.2, 0.3, 0.1],
        [0.0, 0.5, 0.2, 0.1, 0.1, 0.1],
        [0.2, 0.2, 0.2, 0.2, 0.2, 1e-12],
        [0.3, 0.3, 0.3, 0.05, 0.05, 0.0],
        [50.0, 30.0, 20.0, 0.0, 0.0, 0.0],
    ])
    return {"edge_trajectories": traj, "edge_gt": gt, "edge_prob": prob}


#: (inputs, probabilities key or None, max_guesses, horizon, miss_threshold) per run.
RUNS: tuple[tuple[str, str | None, int, int, float], ...] = (
    *((f, p, g, 30, 2.0) for p in (None, "random_prob_softmax", "random_prob_raw",
                                   "random_prob_clip", "random_prob_tied")
      for g in (1, 6) for f in ("random",)),
    ("random", None, 3, 30, 2.0),
    ("random", "random_prob_softmax", 3, 30, 2.0),
    ("random", "random_prob_tied", 3, 30, 2.0),
    ("random", None, 6, 20, 2.0),
    ("random", "random_prob_softmax", 6, 20, 2.0),
    ("random", "random_prob_clip", 6, 20, 2.0),
    ("random", "random_prob_raw", 10, 30, 2.0),  # more guesses allowed than given
    ("random", "random_prob_softmax", 6, 30, 1.0),
    *(("edge", p, g, 30, 2.0) for p in (None, "edge_prob") for g in (1, 2, 6)),
    ("edge", None, 6, 10, 2.0),
    ("edge", "edge_prob", 6, 10, 2.0),
)


# ---------------------------------------------------------------------------------------
# Reference
# ---------------------------------------------------------------------------------------


def install_shims(reference: Path) -> list[str]:
    """Write the map-API stand-in into the scratch export; refuse to replace real files."""
    written = []
    for rel, text in SHIMS.items():
        path = reference / rel
        if path.exists() and not path.read_text().startswith(SHIM_MARKER):
            raise SystemExit(f"{path} is the real module, not a shim: export only "
                             f"{REFERENCE_FILE} and the two __init__.py files")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        written.append(rel)
    return written


def load_reference(reference: Path):
    sys.path.insert(0, str(reference))
    from argoverse.evaluation import eval_forecasting

    if Path(eval_forecasting.__file__).resolve() != (reference / REFERENCE_FILE).resolve():
        raise SystemExit(f"imported {eval_forecasting.__file__}, not the export")
    return eval_forecasting


def call(ref, traj, gt, prob, max_guesses, horizon, miss_threshold, rows) -> dict[str, float]:
    """The reference on sequences ``rows``, in its input format (dicts of lists)."""
    forecasts = {int(b): [traj[b, k] for k in range(traj.shape[1])] for b in rows}
    truth = {int(b): gt[b] for b in rows}
    probs = None if prob is None else {int(b): prob[b].tolist() for b in rows}
    with np.errstate(divide="ignore"):  # -np.log(0.0) inside the reference (edge case 3)
        out = ref.get_displacement_errors_and_miss_rate(
            forecasts, truth, max_guesses, horizon, miss_threshold, probs)
    return {name: float(value) for name, value in out.items()}


def run_all(ref, cases: dict[str, np.ndarray]) -> list[dict]:
    runs = []
    for inputs, prob_key, max_guesses, horizon, miss_threshold in RUNS:
        traj, gt = cases[f"{inputs}_trajectories"], cases[f"{inputs}_gt"]
        prob = None if prob_key is None else cases[prob_key]
        rows = range(len(gt))
        means = call(ref, traj, gt, prob, max_guesses, horizon, miss_threshold, rows)
        per = [call(ref, traj, gt, prob, max_guesses, horizon, miss_threshold, [b])
               for b in rows]
        per_sequence = {name: [p[name] for p in per] for name in means}
        for name, value in means.items():  # the means are the means of the one-sequence calls
            assert abs(np.mean(per_sequence[name]) - value) < 1e-9, (name, inputs, prob_key)
        runs.append({
            "name": f"{inputs}/{prob_key or 'no-prob'}/g{max_guesses}/h{horizon}"
                    f"/t{miss_threshold:g}",
            "inputs": inputs, "probabilities": prob_key, "max_guesses": max_guesses,
            "horizon": horizon, "miss_threshold": miss_threshold,
            "metrics": means, "per_sequence": per_sequence})
    return runs


# ---------------------------------------------------------------------------------------
# Output
# ---------------------------------------------------------------------------------------


def write_readme(out: Path, *, commit: str, ref_sha: str, shims: list[str], runs: list[dict],
                 cases: dict[str, np.ndarray], when: str) -> None:
    shapes = "\n".join(f"  - `{name}` {list(a.shape)}" for name, a in sorted(cases.items()))
    run_lines = "\n".join(
        f"  - `{r['name']}`: " + ", ".join(f"{k} {v:.6g}" for k, v in r["metrics"].items())
        for r in runs)
    text = f"""# AV1 forecasting metrics fixture

What Argoverse 1's public evaluation, `get_displacement_errors_and_miss_rate` in
`argoverse/evaluation/eval_forecasting.py` (argoverse/argoverse-api, MIT), returns on
deterministic inputs. `tests/pipeline/evaluate/test_av1_metrics.py` checks
`pipeline.evaluate.av1_metrics` against it (abs 1e-6).

## Provenance

- Public code: `github:argoverse/argoverse-api` at commit `{commit}`;
  `{REFERENCE_FILE}` sha256 `{ref_sha}`. Exported (that file and the two empty
  `__init__.py` above it) to a scratch folder outside this repository and imported from
  there with this repo's venv (Python {platform.python_version()}, numpy {np.__version__});
  never installed or copied here.
- Shim: the module imports `argoverse.map_representation.map_api.ArgoverseMap` at module
  level, used only by the drivable-area metric. The script writes an import-only stand-in
  (a class that raises if instantiated) into the scratch export: {", ".join(f"`{s}`"
  for s in shims)}. Nothing the displacement metrics run is shimmed.
- Made by `tools/av1_metrics_reference.py` on {when}:

      git --git-dir=/work/.mirror/argoverse+argoverse-api/repo archive HEAD \\
          argoverse/__init__.py argoverse/evaluation/__init__.py \\
          {REFERENCE_FILE} | tar -x -C /tmp/av1-ref
      .venv/bin/python tools/av1_metrics_reference.py --reference /tmp/av1-ref \\
          --git-dir /work/.mirror/argoverse+argoverse-api/repo --out tests/fixtures/av1-metrics

## Files

- `cases.npz` (float64; seed {SEED}): trajectories `[B, K, H, 2]`, ground truth `[B, H, 2]`,
  probabilities `[B, K]`:

{shapes}

  `random`: ground truth at 10 Hz (speed 0-15 m/s, a constant turn rate, origin within
  1 km), guesses = ground truth + a bias growing linearly to N(0, s) at the end + a random
  walk of 0.15 s per step, with the scale s cycling over {list(SCALES)} m per sequence
  (hits and misses at 2 m). Probabilities: `softmax` (normalised), `raw` (U(0.05, 3), to be
  normalised), `clip` (the softmax with the closest guess set to 1e-9, 0 or 0.01, or 0.04,
  rows no longer summing to 1: reaches the reference's 0.05 floor), `tied` (values in
  {{0.1, 0.2, 0.3}}: its stable ranking decides which guesses count).
  `edge`: seven hand-made sequences with exact coordinates (see `edge_cases` in the
  script): a tie in FDE between guesses of different ADE, a guess exactly 2 m away (a hit),
  one 2 m + 1e-9 away (a miss), the ground truth with probability 0, a best guess with
  probability 1e-12, tied probabilities, unnormalised scores.
- `expected.json`: `runs`, one per setting: `inputs`, `probabilities` (a key of
  `cases.npz`, or null for the call without probabilities), `max_guesses`, `horizon`,
  `miss_threshold`; `metrics`, the reference's output on all sequences; `per_sequence`, its
  output for each sequence alone (the reference on a one-sequence dict), in input order.
  The means of `per_sequence` equal `metrics` (checked by the script, 1e-9).

Runs (means):

{run_lines}

## sha256

- `cases.npz` `{sha256_file(out / "cases.npz")}`
- `expected.json` `{sha256_file(out / "expected.json")}`
"""
    (out / "README.md").write_text(text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", type=Path, required=True,
                        help="scratch export of argoverse-api (the evaluation files)")
    parser.add_argument("--git-dir", type=Path, default=None,
                        help="the fetched bare git dir, for the commit")
    parser.add_argument("--out", type=Path, default=Path("tests/fixtures/av1-metrics"))
    args = parser.parse_args()
    reference = args.reference.resolve()

    shims = install_shims(reference)
    ref = load_reference(reference)
    cases = {**random_cases(np.random.default_rng(SEED)), **edge_cases()}
    runs = run_all(ref, cases)

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "cases.npz", **cases)
    commit = git_head(args.git_dir) if args.git_dir else "unknown (no --git-dir)"
    ref_sha = sha256_file(reference / REFERENCE_FILE)
    expected = {"reference": {"repo": "argoverse/argoverse-api", "commit": commit,
                              "file": REFERENCE_FILE, "sha256": ref_sha,
                              "function": "get_displacement_errors_and_miss_rate"},
                "runs": runs}
    (out / "expected.json").write_text(json.dumps(expected, indent=1) + "\n")
    when = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    write_readme(out, commit=commit, ref_sha=ref_sha, shims=shims, runs=runs, cases=cases,
                 when=when)
    print(f"wrote {len(runs)} runs to {out}")


if __name__ == "__main__":
    main()

"""``tempens eval-study``: study v3's arms, each TempEns decoder against its latest-only
control, over every agent a split's cache holds (``docs/repro-v3.md``).

A decoder's role comes from its record: ``--input latest`` ones are controls, the others
TempEns decoders. On a QCNet base its arm is its injection point (``refine``, ``propose``)
and, when trained with frame dropout, ``+dropout``, which shares its injection point's
controls; on an mmTrans base (study AV1, ``docs/repro-av1.md``) its arm is its aggregation
(``add``, ``mean``), and every arm shares the ``add`` controls (the latest frame alone is
the same input to both). Decoders pair by their training seed. An AV1 variant is scored
with argoverse-api's metrics. Every agent is scored with av2's metrics once per decoder, and each
TempEns decoder again with only its latest m frames valid (``--frames``). The intervals
resample scenarios (``pipeline.study.stats``); the JSON keeps the per-agent minFDE6 of
each row beside the summary, so an analysis can be redone without the decoders.

Each part's rows are kept under ``<cache>/<variant>/<split>.eval-study/<key>/`` as it
finishes, ``key`` a digest of everything the rows depend on, so a run stopped at any point
(v3's val takes hours) resumes with the parts it had; they are removed once the report is
written.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from av2.datasets.motion_forecasting.data_schema import TrackCategory
from distributed import as_completed
from tqdm import tqdm

from model.aggregation.card import DecoderCard
from model.aggregation.checkpoint import load_aggregation
from model.base import MMTRANS
from model.bases import base_card
from model.checkpoint import sha256_file
from model.errors import InputError
from model.variant import AV1, get_variant
from pipeline.cache.reader import QueryCache, cache_fingerprint, expected_provenance
from pipeline.cache.store import cache_path
from pipeline.cluster import ClusterSpec, add_cluster_arguments, dask_client
from pipeline.evaluate.av1_metrics import av1_agent_metrics
from pipeline.evaluate.baselines import softmax
from pipeline.evaluate.metrics import agent_metrics, kept_agents
from pipeline.files import atomic_write, shown_path
from pipeline.options import (
    add_base_ckpt,
    add_cache,
    add_device,
    add_shards,
    add_variant,
    spec_from_args,
)
from pipeline.study.intent import behaviour_index, intent_flags
from pipeline.study.report import study_markdown
from pipeline.study.stats import Clusters, seeded_difference

METRICS = ("minFDE6", "MR6", "minADE6", "brier_minFDE6")
SINGLE = "single_frame"
CONTROL, TEMPENS = "control", "tempens"
FOCAL = TrackCategory.FOCAL_TRACK.value
PART_SIZE = 2048  # samples a Dask task scores; the unit a stopped run resumes from


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_variant(parser)
    parser.add_argument("--split", default="val", help="a split with ground truth")
    add_cache(parser)
    add_shards(parser)
    add_base_ckpt(parser, help="the base checkpoint the cache was built with")
    parser.add_argument("--decoders", type=Path, nargs="+", required=True,
                        help="trained decoders (agg.ckpt): TempEns ones and their latest-only "
                             "controls, paired by seed")
    parser.add_argument("--frames", type=int, nargs="+", default=[1, 2, 5, 10],
                        help="score each TempEns decoder with only its latest m frames valid")
    parser.add_argument("--name", default=None, help="report stem (default study-<variant>-"
                                                     "<split>)")
    parser.add_argument("--out", type=Path, default=Path("reports"))
    parser.add_argument("--agents-out", type=Path, default=None,
                        help="also write every row's per-agent minFDE6 here (.npz)")
    parser.add_argument("--world", type=Path, default=None,
                        help="the world's root, when it records its agents' intent "
                             "(behaviour_<id>.json): also split every endpoint by whether the "
                             "agent's intent changed within the frames")
    parser.add_argument("--study", default=None,
                        help="the study the report's heading names (default: v3, or AV1 on an "
                             "AV1 variant)")
    parser.add_argument("--batch-size", type=int, default=256)
    add_device(parser, help="where the decoders run")
    parser.add_argument("--n-resamples", type=int, default=2000)
    add_cluster_arguments(parser)


@dataclass(frozen=True)
class StudySpec:
    """Study v3's analysis of one variant's decoders on one split."""

    base_ckpt: Path
    decoders: tuple[Path, ...]
    cache: Path
    shards: Path
    variant: str = "50_60"
    split: str = "val"
    frames: tuple[int, ...] = (1, 2, 5, 10)
    name: str | None = None
    out: Path = Path("reports")
    agents_out: Path | None = None  # the per-agent minFDE6 of every row (.npz)
    world: Path | None = None  # a world with behaviour files: the split by intent change
    study: str | None = None  # the heading's name (None: v3, or AV1 on an AV1 variant)
    batch_size: int = 256
    device: str = "cpu"
    n_resamples: int = 2000
    cluster: ClusterSpec = ClusterSpec()  # the decoders run on Dask, one part of val a task


@dataclass(frozen=True)
class Decoder:
    """A decoder's place in the study, from its record (the Dask tasks load its weights)."""

    path: Path
    arm: str
    role: str
    seed: int | None
    pairs: str  # the arm of the controls it is compared with (a control: its own)

    @property
    def label(self) -> str:
        """The decoder's row: ``<arm>/<role>/s<seed>``."""
        return f"{self.arm}/{self.role}/s{self.seed}"


#: An mmTrans arm's controls: the latest frame alone, summed or averaged, is the same input.
PROPOSAL_CONTROL = "add"


def arm_of(card: DecoderCard, base_kind: str) -> tuple[str, str, str]:
    """(arm, role, the arm of its controls) of a decoder on a base of ``base_kind``."""
    if card.input not in ("temporal", "latest"):
        raise InputError(f"a {card.input}-ensemble decoder is not an arm of the study")
    if base_kind == MMTRANS:
        if card.input == "latest":
            return card.agg, CONTROL, card.agg
        return card.agg, TEMPENS, PROPOSAL_CONTROL
    if card.input == "latest":
        return card.inject, CONTROL, card.inject
    return card.inject + ("+dropout" if card.frame_dropout else ""), TEMPENS, card.inject


def load_arms(spec: StudySpec, base_sha: str, base_kind: str) -> list[Decoder]:
    """The decoders, checked (each loads, strictly, on this base): one per (arm, role,
    seed), each TempEns seed with its control."""
    decoders, seen = [], {}
    for path in spec.decoders:
        _, card = load_aggregation(path, expect_base_sha=base_sha)
        card.check_variant(get_variant(spec.variant), path)
        arm, role, pairs = arm_of(card, base_kind)
        key = (arm, role, card.seed)
        if key in seen:
            raise InputError(f"{path}: a second {role} of arm {arm} with seed {key[2]} "
                             f"(the first: {seen[key]})")
        seen[key] = path
        decoders.append(Decoder(path, arm, role, card.seed, pairs))
    controls = {(d.arm, d.seed) for d in decoders if d.role == CONTROL}
    for d in decoders:
        if d.role == TEMPENS and (d.pairs, d.seed) not in controls:
            raise InputError(f"{d.path}: no latest-only control of {d.pairs} with "
                             f"seed {d.seed} among --decoders")
    if not any(d.role == TEMPENS for d in decoders):
        raise InputError("--decoders: no TempEns decoder (all are --input latest controls)")
    return decoders


def limit_frames(frame_mask: torch.Tensor, m: int) -> torch.Tensor:
    """``frame_mask [B, M]`` with only its latest ``m`` frames left valid."""
    mask = frame_mask.clone()
    if m < mask.shape[1]:
        mask[:, :mask.shape[1] - m] = False
    return mask


@torch.inference_mode()
def score_range(cache_path: Path, expect: dict, decoders: list[tuple[str, str, Path]],
                frames: tuple[int, ...], lo: int, hi: int, batch_size: int, device: str,
                threads: int = 1, av1: bool = False) -> dict[str, dict[str, np.ndarray]]:
    """Samples ``lo:hi`` of the cache: row -> metric -> per-agent values over those with a
    valid ground-truth step, and ``agents``: scenario_id, category. Rows: ``single_frame``,
    each decoder's ``label`` (all frames; a control its latest), ``<label>@m`` for a TempEns
    one at each m of ``frames`` but the last (all M). ``decoders``: (label, role, agg.ckpt)
    of each; ``av1``: scored with argoverse-api's metrics. One Dask task."""
    torch.set_num_threads(threads)
    cache = QueryCache(cache_path, expect)
    modules = [(label, role, load_aggregation(path)[0].to(device))
               for label, role, path in decoders]
    parts: dict[str, dict[str, list]] = {}

    def add(row: str, traj: torch.Tensor, pi: torch.Tensor, gt, gt_mask) -> None:
        score = av1_agent_metrics if av1 else agent_metrics
        metrics = score(traj.cpu().numpy(), softmax(pi.cpu().numpy()), gt, gt_mask)
        for metric in METRICS:
            parts.setdefault(row, {}).setdefault(metric, []).append(metrics[metric])

    for start in range(lo, hi, batch_size):
        batch = cache.read(np.arange(start, min(start + batch_size, hi)))
        keep = kept_agents(batch.gt_mask.numpy())
        gt, gt_mask = batch.gt.numpy(), batch.gt_mask.numpy()
        agents = parts.setdefault("agents", {})
        agents.setdefault("scenario_id", []).append(np.asarray(batch.scenario_id)[keep])
        agents.setdefault("category", []).append(batch.category.numpy()[keep])
        agents.setdefault("track_id", []).append(np.asarray(batch.track_id)[keep])
        add(SINGLE, batch.traj[:, -1], batch.pi[:, -1], gt, gt_mask)
        on_device = batch.to(device)
        for label, role, module in modules:
            for m in (1,) if role == CONTROL else frames:
                out = module(dataclasses.replace(
                    on_device, frame_mask=limit_frames(on_device.frame_mask, m)))
                row = label if m == frames[-1] or role == CONTROL else f"{label}@{m}"
                add(row, out["loc_refine"], out["pi"], gt, gt_mask)
    return {row: {k: np.concatenate(v) for k, v in cols.items()} for row, cols in parts.items()}


def parts_folder(cache: QueryCache, decoders: list[Decoder], frames: tuple[int, ...],
                 batch_size: int, device: str, part_size: int) -> Path:
    """Where a run keeps its finished parts: one folder per digest of the cache's content,
    each decoder's label and weights, the frame counts and how the samples are batched."""
    key = json.dumps({"cache": cache_fingerprint(cache), "frames": list(frames),
                      "decoders": [(d.label, d.role, sha256_file(d.path)) for d in decoders],
                      "batch_size": batch_size, "device": device, "part_size": part_size})
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    return cache.path.with_suffix(".eval-study") / digest


def save_part(path: Path, rows: dict[str, dict[str, np.ndarray]]) -> None:
    arrays = {f"{row}|{metric}": values for row, cols in rows.items()
              for metric, values in cols.items()}
    atomic_write(path, lambda tmp: write_npz(tmp, arrays))


def load_part(path: Path) -> dict[str, dict[str, np.ndarray]]:
    rows: dict[str, dict[str, np.ndarray]] = {}
    with np.load(path) as arrays:
        for name in arrays.files:
            row, metric = name.rsplit("|", 1)
            rows.setdefault(row, {})[metric] = arrays[name]
    return rows


def score(cache: QueryCache, decoders: list[Decoder], frames: tuple[int, ...],
          batch_size: int, device: str, cluster: ClusterSpec, part_size: int = PART_SIZE,
          parts: Path | None = None, av1: bool = False) -> dict[str, dict[str, np.ndarray]]:
    """``score_range`` over the whole cache in parts of ``part_size`` samples, on Dask;
    the parts' rows concatenated in the cache's order. With ``parts``, each finished part
    is saved there and a part already there is read instead of scored."""
    plan = [(d.label, d.role, d.path) for d in decoders]
    ranges = [(lo, min(lo + part_size, len(cache))) for lo in range(0, len(cache), part_size)]
    saved = {i: parts / f"part-{i:05d}.npz" for i in range(len(ranges))} if parts else {}
    done = {i: load_part(path) for i, path in saved.items() if path.exists()}
    if parts is not None:
        parts.mkdir(parents=True, exist_ok=True)
    with dask_client(cluster, device) as client:
        part_of = {client.submit(score_range, cache.path, cache.provenance, plan, frames, lo,
                                 hi, batch_size, device, cluster.threads_per_worker, av1,
                                 pure=False): i for i, (lo, hi) in enumerate(ranges)
                   if i not in done}
        reused = sum(ranges[i][1] - ranges[i][0] for i in done)
        with tqdm(total=len(cache), initial=reused, desc="eval-study", unit="agent") as bar:
            for future in as_completed(list(part_of)):
                i = part_of[future]
                done[i] = future.result()
                if parts is not None:
                    save_part(saved[i], done[i])
                bar.update(ranges[i][1] - ranges[i][0])
                future.release()
    ordered = [done[i] for i in range(len(ranges))]
    return {row: {k: np.concatenate([part[row][k] for part in ordered]) for k in cols}
            for row, cols in ordered[0].items()}


def summarise(rows: dict, decoders: list[Decoder], frames: tuple[int, ...], n_resamples: int,
              subset: np.ndarray) -> dict:
    """Means, (a) and (b) of every arm over the agents ``subset`` (bool [A]); ``frames``
    ascending, the last all M."""
    ids = rows["agents"]["scenario_id"][subset]
    clusters = Clusters.of(ids)

    def values(row: str, metric: str = "minFDE6") -> np.ndarray:
        return rows[row][metric][subset]

    single = {m: float(values(SINGLE, m).mean()) for m in METRICS}
    arms = {}
    for arm in dict.fromkeys(d.arm for d in decoders if d.role == TEMPENS):
        mine = sorted((d for d in decoders if d.arm == arm and d.role == TEMPENS),
                      key=lambda d: str(d.seed))
        seeds = [d.seed for d in mine]
        control_of = {d.seed: d for d in decoders
                      if d.role == CONTROL and d.arm == mine[0].pairs}
        tempens = np.stack([values(d.label) for d in mine])
        control = np.stack([values(control_of[s].label) for s in seeds])
        b = seeded_difference(tempens, control, clusters, n_resamples)
        a = seeded_difference(tempens, np.broadcast_to(values(SINGLE), tempens.shape),
                              clusters, n_resamples)
        curve = {}
        for m in frames:
            at_m = tempens if m == frames[-1] else np.stack(
                [values(f"{d.label}@{m}") for d in mine])
            curve[str(m)] = {"minFDE6": float(at_m.mean()),
                             "vs_all_frames": seeded_difference(
                                 at_m, tempens, clusters, n_resamples).to_dict()}
        arms[arm] = {
            "seeds": seeds,
            "decoders": {str(d.seed): {"tempens": shown_path(d.path),
                                       "control": shown_path(control_of[d.seed].path)}
                         for d in mine},
            "tempens": {m: float(np.mean([values(d.label, m).mean() for d in mine]))
                        for m in METRICS},
            "control": {m: float(np.mean([values(control_of[s].label, m).mean()
                                          for s in seeds])) for m in METRICS},
            "b": {**b.to_dict(), "agent_sd": float((tempens - control).mean(axis=0).std(ddof=1))},
            "a": a.to_dict(),
            "frames": curve,
        }
    return {"agents": int(subset.sum()), "scenarios": clusters.count,
            "agents_per_scenario": float(subset.sum() / max(clusters.count, 1)),
            "single_frame": single, "mde_target": 0.01 * single["minFDE6"], "arms": arms}


def intent_split(rows: dict, decoders: list[Decoder], frames: tuple[int, ...],
                 n_resamples: int, flags: dict[str, np.ndarray]) -> dict:
    """How often each behaviour fires among the scored agents, and every endpoint over the
    agents whose intent changed within the frames and over the others."""
    rates = {name: float(value.mean()) for name, value in flags.items()}
    split = {"rates": rates, "changed_agents": int(flags["changed"].sum())}
    for name, subset in (("changed", flags["changed"]), ("unchanged", ~flags["changed"])):
        if subset.sum() >= 2:  # a spread needs two
            split[name] = summarise(rows, decoders, frames, n_resamples, subset)
    return split


def choose(summary: dict) -> str:
    """The injection point whose TempEns decoders have the lowest seed-mean minFDE6 (the
    frame-dropout arm is trained on the one chosen on ``select``)."""
    plain = {arm: row["tempens"]["minFDE6"] for arm, row in summary["arms"].items()
             if "+" not in arm}
    return min(plain, key=plain.get)


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    with path.open("wb") as sink:  # a file object: numpy would append .npz to a name
        np.savez_compressed(sink, **arrays)


def run(args: argparse.Namespace) -> int:
    evaluate_study(spec_from_args(StudySpec, args))
    return 0


def evaluate_study(spec: StudySpec) -> Path:
    """Score the arms, write ``<out>/<name>.{json,md}``; -> the JSON's path."""
    started = time.perf_counter()
    variant = get_variant(spec.variant)
    bad = [m for m in spec.frames if not 1 <= m <= variant.num_frames]
    if bad:
        raise InputError(f"--frames {bad}: each must be in 1..{variant.num_frames}")
    # Before any work: a world that records no intent is refused here.
    behaviour = None if spec.world is None else behaviour_index(spec.world)
    base_sha = sha256_file(spec.base_ckpt)
    expect = expected_provenance(spec.base_ckpt, spec.shards, spec.split, variant)
    cache = QueryCache(cache_path(spec.cache, variant, spec.split), expect)
    if not cache.has_gt:
        raise InputError(f"{cache.path}: the {spec.split} split has no ground truth")
    decoders = load_arms(spec, base_sha, base_card(spec.base_ckpt).kind)
    frames = tuple(sorted({*spec.frames, variant.num_frames}))  # the last: every frame
    parts = parts_folder(cache, decoders, frames, spec.batch_size, spec.device, PART_SIZE)
    rows = score(cache, decoders, frames, spec.batch_size, spec.device, spec.cluster,
                 PART_SIZE, parts, variant.dataset == AV1)
    everyone = np.ones(rows["agents"]["category"].shape, bool)
    focal = rows["agents"]["category"] == FOCAL
    summary = {
        "study": spec.study or ("AV1" if variant.dataset == AV1 else "v3"),
        "variant": variant.name, "split": spec.split, "cache": shown_path(cache.path),
        "shard_fingerprint": cache.attrs["shard_fingerprint"],
        "base": {"path": shown_path(spec.base_ckpt), "sha256": base_sha},
        "frames": list(frames),
        "n_resamples": spec.n_resamples,
        "scored": summarise(rows, decoders, frames, spec.n_resamples, everyone),
        "focal": summarise(rows, decoders, frames, spec.n_resamples, focal),
    }
    if behaviour is not None:
        summary["intent"] = intent_split(rows, decoders, frames, spec.n_resamples,
                                         intent_flags(rows["agents"]["scenario_id"],
                                                      rows["agents"]["track_id"], behaviour,
                                                      variant))
    summary["choice"] = choose(summary["scored"])
    name = spec.name or f"study-{variant.name}-{spec.split}"
    spec.out.mkdir(parents=True, exist_ok=True)
    js, md = spec.out / f"{name}.json", spec.out / f"{name}.md"
    atomic_write(js, lambda tmp: tmp.write_text(json.dumps(summary, indent=1)))
    if spec.agents_out is not None:
        per_agent = {"scenario_id": rows["agents"]["scenario_id"],
                     "category": rows["agents"]["category"],
                     **{f"{row}:minFDE6": cols["minFDE6"] for row, cols in rows.items()
                        if row != "agents"}}
        spec.agents_out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(spec.agents_out, lambda tmp: write_npz(tmp, per_agent))
    text = study_markdown(summary)
    atomic_write(md, lambda tmp: tmp.write_text(text))
    shutil.rmtree(parts)
    if not any(parts.parent.iterdir()):
        parts.parent.rmdir()
    print(text)
    scored = summary["scored"]
    print(f"eval-study: {variant.name}/{spec.split}: {scored['agents']} agents of "
          f"{scored['scenarios']} scenarios, {len(decoders)} decoders in "
          f"{time.perf_counter() - started:.0f} s -> {md}, {js}")
    return js

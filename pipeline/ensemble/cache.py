"""Reading R aligned query caches, one per base model, as one ensemble (the paper's Table VII).

Model ensembling needs R bases' predictions for the same targets. Each base has its own query
cache (``pipeline.ensemble.members`` names their roots); ``EnsembleCache`` opens them, checks
that they hold the same samples in the same order, and reads the members' per-sample
predictions beside the first ("primary") cache's full batch.

The aggregation decoder needs one scene encoding: the primary's. Its ``CacheBatch`` (the
latest frame's decoder inputs, ground truth, its own trajectories as the single-frame
baseline) is kept as is, and only the mode queries fed to the decoder are replaced
(``EnsembleBatch.input``):

- ``temporal``: the primary's M frames (the paper's temporal ensembling, one model);
- ``model``: the mean over the R models at the latest frame only (model ensembling with
  learning-based aggregation); earlier frames are masked out;
- ``dual``: the mean over the R models at every frame, then the M frames as in ``temporal``
  (the paper's "ModelEns & TempEns w/ LearnAgg").

Averaging queries of separately trained bases assumes their query spaces roughly agree,
which the paper does (its three instances differ in their number of epochs); the decoder is
trained on the averaged input, so it can adapt to how well they agree.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from model.aggregation.batch import CacheBatch
from model.aggregation.card import INPUTS
from pipeline.cache.reader import QueryCache
from pipeline.cache.store import CacheMismatchError

#: Per-sample fields read from every member: what the averaging and row 1 need.
MEMBER_FIELDS: tuple[str, ...] = ("mode_queries", "frame_mask", "traj", "pi")
#: What training reads from the members (no trajectories).
QUERY_FIELDS: tuple[str, ...] = ("mode_queries", "frame_mask")


class MisalignedCacheError(CacheMismatchError):
    """Member caches that do not hold the same samples in the same order as the primary."""


def sample_keys(cache: QueryCache) -> list[tuple[str, str]]:
    """``(scenario_id, track_id)`` of every sample, in store order."""
    keys = []
    for p in range(len(cache.part_samples)):
        part = cache.part(p)
        keys += [(part.scenario_id[s], t) for s, t in zip(part.scene, part.track_id,
                                                           strict=True)]
    return keys


def check_aligned(primary: QueryCache, member: QueryCache,
                  primary_keys: Sequence[tuple[str, str]]) -> None:
    """Raise ``MisalignedCacheError`` naming ``member`` and its first differing sample."""
    keys = sample_keys(member)
    where = f"{member.path}: not aligned with the primary cache {primary.path}"
    for i, (have, want) in enumerate(zip(keys, primary_keys, strict=False)):
        if have != want:
            raise MisalignedCacheError(f"{where}: sample {i} is (scenario {have[0]}, track "
                                       f"{have[1]}), the primary's is (scenario {want[0]}, "
                                       f"track {want[1]})")
    if len(keys) != len(primary_keys):
        first = (keys if len(keys) > len(primary_keys) else primary_keys)[
            min(len(keys), len(primary_keys))]
        raise MisalignedCacheError(f"{where}: {len(keys)} samples, the primary has "
                                   f"{len(primary_keys)} (first unmatched: scenario {first[0]}, "
                                   f"track {first[1]})")
    if not keys:  # two empty caches: nothing to average, no part to read shapes from
        return
    for field in ("mode_queries", "traj"):
        shapes = [c.part(0).arrays[field].shape[1:] for c in (member, primary)]
        if shapes[0] != shapes[1]:
            raise MisalignedCacheError(f"{where}: {field} per sample is {list(shapes[0])}, "
                                       f"the primary's {list(shapes[1])}")


def read_fields(cache: QueryCache, indices: np.ndarray, fields: Sequence[str]
                ) -> dict[str, np.ndarray]:
    """Per-sample ``fields`` at global ``indices`` (in that order), without the scene rows.

    One read per chunk touched: a shuffled training batch takes its samples from a few
    blocks spread over the store, and a read spanning them would fetch everything between.
    """
    part = np.searchsorted(cache.offsets, indices, side="right") - 1
    chunk = (indices - cache.offsets[part]) // cache.sample_block
    out: dict[str, list[np.ndarray]] = {k: [] for k in fields}
    order = []
    for p, c in np.unique(np.stack([part, chunk], axis=1), axis=0):
        sel = np.flatnonzero((part == p) & (chunk == c))
        local = indices[sel] - cache.offsets[p]
        start, stop = int(local.min()), int(local.max()) + 1
        arrays = cache.part(int(p)).arrays
        for k in fields:
            out[k].append(arrays[k][start:stop][local - start])
        order.append(sel)
    back = np.argsort(np.concatenate(order), kind="stable")
    return {k: np.concatenate(v)[back] for k, v in out.items()}


def model_mean(queries: Tensor, frame_mask: Tensor) -> tuple[Tensor, Tensor]:
    """Mean over the models that predicted each frame.

    queries [B, R, M, K, D], frame_mask [B, R, M] -> (queries [B, M, K, D], mask [B, M]);
    a frame no model predicted is zero and masked. ``where``, not a product, keeps whatever a
    masked frame holds out of the mean.
    """
    valid = frame_mask[..., None, None]
    count = frame_mask.sum(dim=1)
    total = torch.where(valid, queries, 0.0).sum(dim=1)
    return total / count.clamp(min=1).to(total.dtype)[..., None, None], count > 0


@dataclass
class EnsembleBatch:
    """The primary's batch and every model's predictions for its B samples (R models, the
    primary first; M frames, K modes, H steps, D hidden size)."""

    primary: CacheBatch
    mode_queries: Tensor  # [B, R, M, K, D]
    frame_mask: Tensor  # [B, R, M]
    traj: Tensor | None  # [B, R, M, K, H, 2] (None when only queries were read)
    pi: Tensor | None  # [B, R, M, K]

    def input(self, kind: str) -> CacheBatch:
        """The primary's batch with the mode queries a ``kind`` decoder reads (``INPUTS``)."""
        if kind not in INPUTS:
            raise ValueError(f"unknown input {kind!r}; choose one of {INPUTS}")
        if kind == "temporal":
            return self.primary
        if kind == "latest":  # the control: the same decoder fed the latest frame alone
            mask = self.primary.frame_mask.clone()
            mask[:, :-1] = False
            return dataclasses.replace(self.primary, frame_mask=mask)
        queries, mask = model_mean(self.mode_queries, self.frame_mask)
        if kind == "model":
            mask = mask.clone()
            mask[:, :-1] = False
        return dataclasses.replace(self.primary, mode_queries=queries, frame_mask=mask)


class EnsembleCache:
    """R open query caches holding the same samples in the same order, the primary first.

    The caches' provenance is checked when they are opened (``open_ensemble``); this checks
    their alignment and refuses a base that appears twice.
    """

    def __init__(self, primary: QueryCache, members: Sequence[QueryCache] = ()):
        self.primary, self.members = primary, list(members)
        shas = [c.attrs["base_sha256"] for c in self.caches]
        for i, sha in enumerate(shas):
            if sha in shas[:i]:
                raise CacheMismatchError(f"{self.caches[i].path}: base {sha[:12]} is already "
                                         f"in the ensemble ({self.caches[shas.index(sha)].path})")
        keys = sample_keys(primary) if self.members else []
        for member in self.members:
            check_aligned(primary, member, keys)
        self.index = {key: i for i, key in enumerate(keys)}

    @property
    def caches(self) -> list[QueryCache]:
        return [self.primary, *self.members]

    def __len__(self) -> int:
        return len(self.primary)

    def read(self, indices: Sequence[int] | np.ndarray,
             fields: Sequence[str] = MEMBER_FIELDS) -> EnsembleBatch:
        """The samples at global ``indices`` (in that order)."""
        return self.extend(self.primary.read(indices), fields)

    def extend(self, batch: CacheBatch, fields: Sequence[str] = MEMBER_FIELDS) -> EnsembleBatch:
        """Add the members' ``fields`` (``MEMBER_FIELDS`` or ``QUERY_FIELDS``) to a batch of the
        primary, matched by scenario and track id."""
        own = {k: getattr(batch, k) for k in fields}
        stacked = {k: [v] for k, v in own.items()}
        if self.members:
            indices = np.asarray([self.index[k] for k in zip(batch.scenario_id, batch.track_id,
                                                              strict=True)], dtype=np.int64)
            for member in self.members:
                for k, v in read_fields(member, indices, fields).items():
                    stacked[k].append(torch.from_numpy(v).to(own[k].dtype))
        out = {k: torch.stack(v, dim=1) for k, v in stacked.items()}
        return EnsembleBatch(primary=batch, mode_queries=out["mode_queries"],
                             frame_mask=out["frame_mask"], traj=out.get("traj"),
                             pi=out.get("pi"))


def open_ensemble(primary: Path | str, expect: dict, members: Sequence[Path | str] = (),
                  member_shas: Sequence[str] = ()) -> EnsembleCache:
    """Open and check the primary cache against ``expect`` and each member against the same
    expectation with its own base sha256 and the primary's shard fingerprint.

    Members may have other base hyperparameters (e.g. their number of epochs): the alignment
    check compares the shapes that are averaged. Raises ``CacheMismatchError`` naming the
    cache and field for a cache of another base, variant, split or shards,
    ``MisalignedCacheError`` for other samples.
    """
    if len(members) != len(member_shas):
        raise ValueError(f"{len(members)} member caches for {len(member_shas)} base sha256s")
    head = QueryCache(primary, expect)
    shared = {k: v for k, v in expect.items() if k != "base_hparams"}
    shared["shard_fingerprint"] = head.attrs["shard_fingerprint"]
    return EnsembleCache(head, [QueryCache(path, {**shared, "base_sha256": sha})
                                for path, sha in zip(members, member_shas, strict=True)])

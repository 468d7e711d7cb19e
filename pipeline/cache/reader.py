"""Reading the query cache: provenance checks, blocks of samples, ``CacheBatch`` assembly.

``QueryCache`` concatenates the parts of a store virtually (sample ``i`` is sample
``i - offset[p]`` of part ``p``). Reads go by *blocks*: a run of samples of one part and the
scenes they reference, aligned to the store's chunks (``blocks()``), so training reads whole
chunks. ``assemble`` turns samples picked from one or more blocks into a ``CacheBatch`` whose
``inputs`` are a valid decoder batch over exactly those samples: each referenced scene once,
its neighbour and polygon rows concatenated, indices shifted.

Zarr handles are opened lazily and reopened after a fork, so a ``QueryCache`` can be handed
to DataLoader worker processes.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import zarr
from torch import Tensor
from zarr.core.sync import sync

from model.aggregation.batch import CacheBatch
from model.base import kind_of
from model.bases import base_card
from model.checkpoint import sha256_file
from model.qcnet.modules.decoder import DecoderInputs, QCNetDecoder
from model.variant import Variant
from pipeline.cache.store import (
    GT_FIELDS,
    KIND,
    NBR_FIELDS,
    PL_FIELDS,
    PROVENANCE_KEYS,
    SAMPLE_FIELDS,
    SCHEMA_VERSION,
    CacheFormatError,
    CacheMismatchError,
    code_version,
    damaged,
    first_difference,
    part_name,
    provenance,
    stored_fields,
)
from pipeline.shards.reader import ShardStore


def expected_provenance(base_ckpt: Path | str, shards: Path | str, split: str,
                        variant: Variant) -> dict:
    """The provenance a cache of ``variant``/``split`` built from these inputs must have."""
    hparams = base_card(base_ckpt).hparams
    fingerprint = ShardStore(shards, split).fingerprint
    return provenance(variant, split, sha256_file(base_ckpt), hparams, fingerprint)


@dataclass
class Block:
    """Samples [start, stop) of one part as numpy arrays, with the scenes they reference.

    ``samples[field]`` has n rows; ``samples["scene"]`` indexes this block's s scenes, whose
    neighbour rows are ``nbr[field][nbr_offset[j]:nbr_offset[j + 1]]`` (polygons alike).
    """

    samples: dict[str, np.ndarray]
    nbr: dict[str, np.ndarray]
    nbr_offset: np.ndarray  # [s + 1]
    pl: dict[str, np.ndarray]
    pl_offset: np.ndarray  # [s + 1]
    scenario_id: list[str]  # [s]
    track_id: list[str]  # [n]

    def __len__(self) -> int:
        return len(self.track_id)


class _Part:
    """One part: its arrays and the small per-part metadata, read once."""

    def __init__(self, path: Path, fields: Sequence[str]):
        self.path = path
        group = zarr.open_group(str(path), mode="r")
        attrs = group.attrs.asdict()
        if not attrs.get("complete"):
            raise CacheFormatError(f"{path}: part is incomplete")
        try:
            self.arrays = {k: group[k] for k in fields}
            self.scene = group["scene"][:]
            self.nbr_offset = group["nbr_offset"][:]
            self.pl_offset = group["pl_offset"][:]
        except (ValueError, RuntimeError, OSError, KeyError) as err:
            raise damaged(path, err) from None
        self.scenario_id: list[str] = attrs["scenario_id"]
        self.track_id: list[str] = attrs["track_id"]

    def block(self, start: int, stop: int) -> Block:
        s0, s1 = int(self.scene[start]), int(self.scene[stop - 1]) + 1
        n0, n1 = int(self.nbr_offset[s0]), int(self.nbr_offset[s1])
        p0, p1 = int(self.pl_offset[s0]), int(self.pl_offset[s1])
        ranges = {k: (start, stop) for k in self.arrays if k in SAMPLE_FIELDS and k != "scene"}
        ranges.update({k: (n0, n1) for k in NBR_FIELDS if k in self.arrays})
        ranges.update({k: (p0, p1) for k in PL_FIELDS if k in self.arrays})
        data = self._read(ranges)
        samples = {k: data[k] for k in ranges if k in SAMPLE_FIELDS}
        samples["scene"] = self.scene[start:stop] - s0
        return Block(
            samples=samples,
            nbr={k: data[k] for k in NBR_FIELDS if k in data},
            nbr_offset=self.nbr_offset[s0:s1 + 1] - n0,
            pl={k: data[k] for k in PL_FIELDS if k in data},
            pl_offset=self.pl_offset[s0:s1 + 1] - p0,
            scenario_id=self.scenario_id[s0:s1],
            track_id=self.track_id[start:stop],
        )

    def _read(self, ranges: dict[str, tuple[int, int]]) -> dict[str, np.ndarray]:
        """Row ranges of several arrays, read concurrently in one trip to Zarr's event loop
        (one blocking read per array spends more in thread hand-offs than in the read)."""

        async def gather() -> list:
            return await asyncio.gather(*(self.arrays[k].async_array.getitem(slice(a, b))
                                          for k, (a, b) in ranges.items()))

        try:
            return dict(zip(ranges, sync(gather()), strict=True))
        except (ValueError, RuntimeError, OSError) as err:  # a CRC mismatch, a cut file
            raise damaged(self.path, err) from None


class QueryCache:
    """A complete query cache, checked against the running code and ``expect``.

    ``expect`` maps provenance keys (``store.PROVENANCE_KEYS``, e.g. from
    ``expected_provenance``) to the values the caller needs; the schema and code versions
    are always checked. Raises ``CacheMismatchError`` naming the first differing field and
    ``CacheFormatError`` for a missing, foreign or incomplete store.
    """

    def __init__(self, path: Path | str, expect: dict | None = None):
        self.path = Path(path)
        if not (self.path / "zarr.json").is_file():
            raise CacheFormatError(f"{self.path}: no query cache (run `tempens cache-queries`)")
        attrs = zarr.open_group(str(self.path), mode="r").attrs.asdict()
        if attrs.get("kind") != KIND:
            raise CacheFormatError(f"{self.path}: not a query cache")
        wanted = {"schema_version": SCHEMA_VERSION, "code_version": code_version(),
                  **(expect or {})}
        unknown = set(wanted) - set(PROVENANCE_KEYS)
        if unknown:
            raise ValueError(f"unknown provenance keys {sorted(unknown)}; "
                             f"choose from {PROVENANCE_KEYS}")
        diff = first_difference(attrs, wanted, PROVENANCE_KEYS)
        if diff is not None:
            raise CacheMismatchError(f"{self.path}: built from other inputs: {diff}")
        if not attrs.get("complete"):
            raise CacheFormatError(f"{self.path}: incomplete (a run was interrupted); rerun "
                                   "`tempens cache-queries` to finish it")
        self.attrs = attrs
        self.has_gt = attrs["split"] != "test"
        self.sample_block: int = attrs["sample_block"]
        self.part_samples: list[int] = attrs["part_samples"]
        self.offsets = np.concatenate([[0], np.cumsum(self.part_samples, dtype=np.int64)])
        self.kind = kind_of(attrs["base_hparams"])
        self.fields = [k for k in stored_fields(self.kind) if self.has_gt or k not in GT_FIELDS]
        self._parts: dict[int, _Part] = {}
        self._pid = os.getpid()

    @property
    def provenance(self) -> dict:
        return {k: self.attrs[k] for k in PROVENANCE_KEYS}

    @property
    def failures(self) -> list[dict]:
        return self.attrs["failures"]

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def part(self, index: int) -> _Part:
        if self._pid != os.getpid():  # forked: Zarr handles belong to the parent
            self._parts, self._pid = {}, os.getpid()
        if index not in self._parts:
            self._parts[index] = _Part(self.path / "parts" / part_name(index), self.fields)
        return self._parts[index]

    def blocks(self) -> list[tuple[int, int, int]]:
        """``(part, start, stop)`` of every chunk-aligned run of samples, in store order."""
        return [(p, s, min(s + self.sample_block, n))
                for p, n in enumerate(self.part_samples)
                for s in range(0, n, self.sample_block)]

    def block(self, part: int, start: int, stop: int) -> Block:
        return self.part(part).block(start, stop)

    def read(self, indices: Sequence[int] | np.ndarray) -> CacheBatch:
        """The samples at global ``indices`` (in that order) as one batch."""
        indices = np.asarray(indices, dtype=np.int64)
        if indices.size == 0 or indices.min() < 0 or indices.max() >= len(self):
            raise IndexError(f"indices must be within [0, {len(self)}) and non-empty")
        part = np.searchsorted(self.offsets, indices, side="right") - 1
        pieces, order = [], []
        for p in np.unique(part):
            sel = np.flatnonzero(part == p)
            local = indices[sel] - self.offsets[p]
            start, stop = int(local.min()), int(local.max()) + 1
            pieces.append((self.block(int(p), start, stop), local - start))
            order.append(sel)
        batch = assemble(pieces)
        return take(batch, np.argsort(np.concatenate(order), kind="stable"))


def _rows(offset: np.ndarray, scenes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``scenes`` in a ragged array -> (row indices, first output row per scene)."""
    counts = offset[scenes + 1] - offset[scenes]
    first = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    rows = np.repeat(offset[scenes] - first, counts) + np.arange(int(counts.sum()))
    return rows, first


def _tensor(a: np.ndarray) -> Tensor:
    if a.dtype.kind == "f":
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))
    if a.dtype == bool or a.dtype == np.uint8:
        return torch.from_numpy(np.ascontiguousarray(a))
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.int64))


def assemble(pieces: Sequence[tuple[Block, np.ndarray]]) -> CacheBatch:
    """Samples ``idx`` of each block -> one ``CacheBatch`` (float32 tensors, B = sum |idx|).

    For a QCNet cache this rebuilds exactly what the base decoder saw at the latest frame for
    those targets: ``base.decoder.decode(batch.inputs, base.decoder.build_graph(batch.inputs))``
    gives the base's latest-frame outputs (see ``base_outputs``). A cache without the latest
    frame's decoder inputs (an mmTrans base's) gives ``inputs`` None.
    """
    samples: dict[str, list[np.ndarray]] = {}
    nbr: dict[str, list[np.ndarray]] = {k: [] for k in pieces[0][0].nbr}
    pl: dict[str, list[np.ndarray]] = {k: [] for k in pieces[0][0].pl}
    batch_target, target_nbr, batch_nbr, batch_pl = [], [], [], []
    scenario_id, track_id = [], []
    scenes = rows_nbr = rows_pl = 0
    for block, idx in pieces:
        for key, values in block.samples.items():
            if key not in ("scene", "target_nbr"):
                samples.setdefault(key, []).append(values[idx])
        used, local = np.unique(block.samples["scene"][idx], return_inverse=True)
        n_rows, n_first = _rows(block.nbr_offset, used)
        p_rows, _ = _rows(block.pl_offset, used)
        for key in nbr:
            nbr[key].append(block.nbr[key][n_rows])
        for key in pl:
            pl[key].append(block.pl[key][p_rows])
        batch_target.append(scenes + local)
        if "target_nbr" in block.samples:
            own = block.samples["target_nbr"][idx]
            target_nbr.append(np.where(own >= 0, rows_nbr + n_first[local] + own, -1))
        batch_nbr.append(scenes + np.repeat(np.arange(used.size), np.diff(block.nbr_offset)[used]))
        batch_pl.append(scenes + np.repeat(np.arange(used.size), np.diff(block.pl_offset)[used]))
        scenario_id += [block.scenario_id[s] for s in used[local]]
        track_id += [block.track_id[i] for i in idx]
        scenes += used.size
        rows_nbr += n_rows.size
        rows_pl += p_rows.size
    cat = {k: _tensor(np.concatenate(v)) for k, v in samples.items()}
    num_targets = len(track_id)
    inputs = None if "x_hist" not in cat else DecoderInputs(
        x_hist=cat["x_hist"], pos_hist=cat["pos_hist"], head_hist=cat["head_hist"],
        mask_hist=cat["mask_hist"], mask_dst=torch.ones(num_targets, dtype=torch.bool),
        batch_target=_tensor(np.concatenate(batch_target)),
        **{k: _tensor(np.concatenate(v)) for k, v in nbr.items()},
        batch_nbr=_tensor(np.concatenate(batch_nbr)),
        target_nbr=_tensor(np.concatenate(target_nbr)),
        **{k: _tensor(np.concatenate(v)) for k, v in pl.items()},
        batch_pl=_tensor(np.concatenate(batch_pl)),
        num_scenes=scenes,
    )
    return CacheBatch(
        inputs=inputs, mode_queries=cat["mode_queries"], frame_mask=cat["frame_mask"],
        traj=cat["traj"], pi=cat["pi"], gt=cat.get("gt"), gt_mask=cat.get("gt_mask"),
        category=cat["category"], scenario_id=scenario_id, track_id=track_id,
        pos_hist=cat["pos_hist"], head_hist=cat["head_hist"], mask_hist=cat["mask_hist"],
    )


def take(batch: CacheBatch, order: np.ndarray) -> CacheBatch:
    """The same batch with its samples permuted (scenes and their rows unchanged)."""
    idx = torch.from_numpy(np.asarray(order, dtype=np.int64))
    inputs = batch.inputs
    per_target = ("x_hist", "pos_hist", "head_hist", "mask_hist", "mask_dst", "batch_target",
                  "target_nbr")
    if inputs is not None:
        inputs = DecoderInputs(**{k: (v[idx] if k in per_target else v)
                                  for k, v in vars(inputs).items()})
    return CacheBatch(
        inputs=inputs, mode_queries=batch.mode_queries[idx], frame_mask=batch.frame_mask[idx],
        traj=batch.traj[idx], pi=batch.pi[idx],
        gt=None if batch.gt is None else batch.gt[idx],
        gt_mask=None if batch.gt_mask is None else batch.gt_mask[idx],
        category=batch.category[idx], scenario_id=[batch.scenario_id[i] for i in order],
        track_id=[batch.track_id[i] for i in order],
        **{k: getattr(batch, k)[idx] for k in ("pos_hist", "head_hist", "mask_hist")},
    )


@torch.inference_mode()
def base_outputs(decoder: QCNetDecoder, batch: CacheBatch) -> dict[str, Tensor]:
    """Rerun a base decoder on a cached batch: its latest-frame outputs for the B targets
    (mode_queries [B, K, D], loc_refine [B, K, F, 2] in each target's latest frame, pi ...)."""
    return decoder.decode(batch.inputs, decoder.build_graph(batch.inputs))


def cache_fingerprint(cache: QueryCache) -> str:
    """SHA-256 of a complete cache's root attributes.

    They are deterministic (provenance, build options, per-part sample counts, failures) and
    identify the cache's content; the store has no fingerprint attribute of its own.
    """
    return hashlib.sha256(json.dumps(cache.attrs, sort_keys=True).encode()).hexdigest()

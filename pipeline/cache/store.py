"""The query cache's on-disk layout: schema, dtypes, chunking, codecs and provenance.

One Zarr v3 store per variant and split, ``<out>/<variant>/<split>.zarr``::

    zarr.json            root group; attrs = provenance, plan, summary (see ``provenance``)
    parts/zarr.json      group of the parts
    parts/00000/         one part = one task = one writer: a contiguous run of scenarios
        zarr.json        attrs: planned and cached scenario ids, track ids, failures
        <array>/         one array per field below, each a single Zarr shard
    .tmp/                parts being written (renamed into ``parts/`` when complete)

A part holds n samples (target agents, in scenario order then window-row order), the s
scenes they belong to (the latest window of each scenario with a target) and, per scene,
the neighbour agents and polygons within the base decoder's radii of its targets. Fields:

========================  ==================  =====  ==========================================
field                     shape               axis   meaning
========================  ==================  =====  ==========================================
mode_queries              [n, M, K, D]        sample refined mode queries of the M frames
frame_mask                [n, M]              sample the base predicted the target at frame
traj                      [n, M, K, H, 2]     sample loc_refine on the horizon, latest frame
pi                        [n, M, K]           sample mode logits
gt, gt_mask               [n, H, 2], [n, H]   sample future in the latest frame (not on test)
x_hist                    [n, Tm, D]          sample target embeddings, last Tm steps
pos_hist, head_hist       [n, Tm, 2], [n, Tm] sample their city poses
mask_hist                 [n, Tm]             sample their validity
scene                     [n]                 sample scene row within the part
target_nbr                [n]                 sample own row among the scene's neighbours, -1
category                  [n]                 sample AV2 track category
nbr_offset, pl_offset     [s + 1]             scene  first neighbour / polygon row per scene
x_nbr, pos_nbr, head_nbr  [N, D], [N, 2], [N] nbr    neighbour embeddings and poses at T-1
valid_nbr                 [N]                 nbr    valid at T-1
x_pl, pos_pl, orient_pl   [P, D], [P, 2], [P] pl     polygon embeddings and poses
========================  ==================  =====  ==========================================

A cache of an mmTransformer base (its ``base_hparams`` name the base ``mmtrans``) holds the same
per-sample mode fields, its proposal features [M, K, 2H] as ``mode_queries``, and of the
latest frame only ``pos_hist``, ``head_hist``, ``mask_hist`` over the last two steps
(``stored_fields``): its aggregation decoder reads no scene. Its scenes have no rows.

Dtypes: embeddings and mode queries in float16 (``EMBEDDING_FIELDS``; the tests show the
decoder rerun from float16 moves minADE/minFDE by < 1e-3 m); everything geometric stays
float32: city coordinates (~1e3-1e4 m) lose decimetres in float16, and ``traj`` feeds the
trajectory-level baselines directly.

Layout (measured by ``tempens bench-cache`` on the full-size layout): every per-sample array
is chunked by the same ``sample_block`` samples (~1 MB or more of the largest array) so reads
stay chunk-aligned; each array of a part is a single Zarr shard written in one call by the
part's one task. Sharding keeps a train split at ~35k files instead of ~1.1M chunk files,
at the cost of slower block reads that stay far above what the aggregation decoder trains on
(docs/design.md, "Measured figures"). Scenes are pruned to the rows
the decoder's radius searches can reach from their targets (exact, ``writer.prune_scene``):
with the full model's 150 m radii that drops ~45 % of the neighbours and no polygon of the
fixture scenes.
"""

from __future__ import annotations

import importlib.metadata
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import BloscCodec, Crc32cCodec

from model.base import QCNET
from model.errors import InputError
from model.variant import Variant

#: Bumped whenever a field, a dtype or the meaning of an attribute changes.
SCHEMA_VERSION = 1

#: Fields stored in the embedding dtype (``--dtype``); the others have fixed dtypes.
EMBEDDING_FIELDS = ("mode_queries", "x_hist", "x_nbr", "x_pl")
SAMPLE_FIELDS = ("mode_queries", "frame_mask", "traj", "pi", "gt", "gt_mask", "x_hist",
                 "pos_hist", "head_hist", "mask_hist", "scene", "target_nbr", "category")
SCENE_FIELDS = ("nbr_offset", "pl_offset")
NBR_FIELDS = ("x_nbr", "pos_nbr", "head_nbr", "valid_nbr")
PL_FIELDS = ("x_pl", "pos_pl", "orient_pl")
#: The targets' last city poses (position, heading, validity), which every cache keeps.
POSE_FIELDS = ("pos_hist", "head_hist", "mask_hist")
#: The rest of the latest frame's decoder inputs, which only QCNet's cache holds: its
#: aggregation decoder reruns the base decoder on them. mmTrans's reads the mode features alone.
DECODER_INPUT_FIELDS = ("x_hist", "target_nbr", *NBR_FIELDS, *PL_FIELDS)
#: The pose steps an mmTrans cache keeps (the latest two: the position and the step before).
MMTRANS_POSE_STEPS = 2
GT_FIELDS = ("gt", "gt_mask")


def stored_fields(kind: str) -> tuple[str, ...]:
    """The per-sample, neighbour and polygon fields a cache of a ``kind`` base holds."""
    every = (*SAMPLE_FIELDS, *NBR_FIELDS, *PL_FIELDS)
    return every if kind == QCNET else tuple(k for k in every if k not in DECODER_INPUT_FIELDS)

FIXED_DTYPES: dict[str, np.dtype] = {
    **{k: np.dtype(np.float32) for k in ("traj", "pi", "gt", "pos_hist", "head_hist", "pos_nbr",
                                         "head_nbr", "pos_pl", "orient_pl")},
    **{k: np.dtype(bool) for k in ("frame_mask", "gt_mask", "mask_hist", "valid_nbr")},
    **{k: np.dtype(np.int32) for k in ("scene", "target_nbr")},
    "category": np.dtype(np.uint8),
    **{k: np.dtype(np.int64) for k in SCENE_FIELDS},
}
EMBEDDING_DTYPES = ("float16", "float32")

#: Target uncompressed bytes of one chunk. Block reads of the three big per-sample arrays
#: cost 1480 / 470 / 180 us per sample with chunks of 4 / 16 / 64 samples (0.1 / 0.4 /
#: 1.5 MB of traj): Zarr's per-chunk cost dominates below ~1 MB (``bench-cache``).
CHUNK_BYTES = 1 << 20
#: Blosc-zstd level 3 with byte shuffle. ``tempens bench-cache`` (full-size layout, fixtures):
#: stored/raw 0.87 at ~300 MB/s decode, against zstd-3 0.90 at ~260 MB/s, zstd-9 0.89,
#: blosc-lz4 0.92 at ~500 MB/s and none ~730 MB/s. float16 mantissas barely compress; the
#: shuffle is what gets the float32 geometry (traj) down.
COMPRESSOR = BloscCodec(cname="zstd", clevel=3, shuffle="shuffle")
#: A CRC-32C of every compressed chunk, checked on every read: without it a flipped bit
#: inside a chunk decodes into wrong numbers silently (the shard index has its own CRC, which
#: catches a truncated file but not that). Parts written before it have none.
CHECKSUM = Crc32cCodec()

#: Marks a Zarr group as a query cache (readers refuse anything else).
KIND = "tempens-query-cache"

#: Provenance attributes a reader compares (``QueryCache(expect=...)``), in this order.
PROVENANCE_KEYS = ("schema_version", "code_version", "variant", "split", "base_sha256",
                   "base_hparams", "shard_fingerprint")


class CacheMismatchError(InputError):
    """A cache built from another checkpoint, other shards or another code/schema version."""


class CacheFormatError(InputError):
    """A cache that is missing, incomplete or not a query cache."""


class DamagedPartError(CacheFormatError):
    """A part whose files no longer decode (truncated, or a checksum that does not match)."""


def damaged(part: Path | str, err: Exception) -> DamagedPartError:
    """The one-line error of a part that failed to decode, and how to rebuild it."""
    reason = (str(err).strip().splitlines() or [type(err).__name__])[0]
    return DamagedPartError(
        f"{part}: damaged cache part ({type(err).__name__}: {reason}); run the same "
        "`tempens cache-queries` again: it checks every part it reuses and rebuilds this one")


def code_version() -> str:
    """The installed ``tempens`` version (part of provenance; no git state, so deterministic)."""
    try:
        return importlib.metadata.version("tempens")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def cache_path(out: Path | str, variant: Variant, split: str) -> Path:
    return Path(out) / variant.name / f"{split}.zarr"


def part_name(index: int) -> str:
    return f"{index:05d}"


def jsonable(value: Any) -> Any:
    """``value`` as JSON reads it back (tuples become lists), so stored and fresh compare."""
    return json.loads(json.dumps(value, sort_keys=True))


def first_difference(stored: dict, expected: dict, keys: tuple[str, ...] | None = None
                     ) -> str | None:
    """``"field: cache has X, expected Y"`` for the first differing key of ``expected``.

    Dict values (the hyperparameters) are compared key by key and named ``field.key``.
    """
    for key in keys or tuple(expected):
        if key not in expected:
            continue
        want, have = jsonable(expected[key]), stored.get(key)
        if isinstance(want, dict) and isinstance(have, dict):
            for sub in sorted(set(want) | set(have)):
                if want.get(sub) != have.get(sub):
                    return (f"{key}.{sub}: cache has {have.get(sub)!r}, "
                            f"expected {want.get(sub)!r}")
        elif want != have:
            return f"{key}: cache has {have!r}, expected {want!r}"
    return None


def provenance(variant: Variant, split: str, base_sha256: str, base_hparams: dict[str, Any],
               shard_fingerprint: str) -> dict[str, Any]:
    """What a cache is built from, as its root attrs record it (``PROVENANCE_KEYS``);
    ``base_hparams`` is ``model.bases.BaseCard.hparams``."""
    return {
        "schema_version": SCHEMA_VERSION,
        "code_version": code_version(),
        "variant": variant.name,
        "split": split,
        "base_sha256": base_sha256,
        "base_hparams": jsonable(base_hparams),
        "shard_fingerprint": shard_fingerprint,
    }


def field_dtype(name: str, embedding_dtype: str) -> np.dtype:
    return np.dtype(embedding_dtype) if name in EMBEDDING_FIELDS else FIXED_DTYPES[name]


def sample_block(row_bytes: dict[str, int]) -> int:
    """Samples per chunk of every per-sample array: a power of two that puts about
    ``CHUNK_BYTES`` (or more) into the chunk of the largest one.

    One block length for all per-sample arrays keeps every read block-aligned.
    """
    largest = max(row_bytes.values())
    return 1 << max(0, math.ceil(math.log2(CHUNK_BYTES / largest)))


def row_chunk(row_bytes: int) -> int:
    """Rows per chunk of a ragged array: about ``CHUNK_BYTES`` each."""
    return max(1, CHUNK_BYTES // max(1, row_bytes))


def write_array(group: zarr.Group, name: str, data: np.ndarray, rows: int) -> None:
    """Write ``data`` as one Zarr shard of chunks of ``rows`` along axis 0.

    The whole array goes in one call, so its shard has exactly one writer.
    """
    rows = max(1, rows)
    chunks = (rows, *data.shape[1:]) if data.ndim else ()
    length = max(1, math.ceil(data.shape[0] / rows)) * rows
    shards = (length, *data.shape[1:]) if data.ndim else None
    group.create_array(name, data=data, chunks=chunks, shards=shards,
                       compressors=(COMPRESSOR, CHECKSUM), fill_value=0)

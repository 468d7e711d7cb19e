"""Training batches of a model or dual ensemble: the primary's batches, members' queries averaged.

The primary cache is read exactly as for temporal ensembling (``RankedCacheDataset``: the same
shuffled blocks, ranks and epochs); each batch then gets the members' mode queries of the same
samples and the averaged input its decoder reads (``pipeline.ensemble.cache``).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

from model.aggregation.batch import CacheBatch
from model.aggregation.card import INPUTS
from pipeline.cache.dataset import RankedCacheDataset
from pipeline.ensemble.cache import QUERY_FIELDS, EnsembleCache, open_ensemble


class EnsembleCacheDataset(RankedCacheDataset):
    """``RankedCacheDataset`` of the primary cache whose batches carry the ``input`` queries.

    ``members`` are the other models' caches of the same split, built by the bases with
    sha256 ``member_shas``; they are checked against ``expect`` (with their own base) and for
    alignment with the primary now, in the parent process.
    """

    def __init__(self, path: Path | str, batch_size: int, shuffle: bool, *, input: str,
                 members: Sequence[Path | str], member_shas: Sequence[str], seed: int = 0,
                 expect: dict | None = None, num_workers: int = 0, equalize: bool = True,
                 max_batches: int | None = None):
        if input not in INPUTS:
            raise ValueError(f"unknown input {input!r}; choose one of {INPUTS}")
        super().__init__(path, batch_size, shuffle, seed=seed, expect=expect,
                         num_workers=num_workers, equalize=equalize, max_batches=max_batches)
        self.input = input
        self.members, self.member_shas = [Path(p) for p in members], list(member_shas)
        self._ensemble: EnsembleCache | None = self._open()

    def _open(self) -> EnsembleCache:
        return open_ensemble(self.path, self.expect or {}, self.members, self.member_shas)

    def __getstate__(self) -> dict:
        # As the primary's store: every worker opens its own.
        return {**super().__getstate__(), "_ensemble": None}

    def __iter__(self) -> Iterator[CacheBatch]:
        if self._ensemble is None:
            self._ensemble = self._open()
        for batch in super().__iter__():
            yield self._ensemble.extend(batch, QUERY_FIELDS).input(self.input)

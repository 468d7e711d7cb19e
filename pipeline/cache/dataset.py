"""The query cache as a PyTorch dataset of ready batches, read in chunk-aligned order.

Each epoch shuffles the store's blocks (one chunk of samples of one part each), deals them
to the DataLoader workers round-robin, and each worker reads ``buffer_blocks`` blocks at a
time, shuffles their samples together and yields batches of ``batch_size``; samples left
over from one buffer start the next, so only each worker's last batch can be short. Every
read is a whole chunk, and every sample comes exactly once per epoch.

Use it with ``DataLoader(dataset, batch_size=None, num_workers=n)``: the dataset batches
itself. The store is opened in each worker on first use (Zarr state must not cross a fork).
Order depends on ``seed``, ``epoch`` and the number of workers only. There is no
``__len__``: the number of batches depends on the number of workers (``num_samples`` is the
epoch's sample count).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch.utils.data

from model.aggregation.batch import CacheBatch
from pipeline.cache.reader import Block, QueryCache, assemble


class CacheDataset(torch.utils.data.IterableDataset):
    """Batches of a query cache; ``shuffle=False`` gives store order (evaluation)."""

    def __init__(self, path: Path | str, batch_size: int, shuffle: bool = True, seed: int = 0,
                 epoch: int = 0, buffer_blocks: int = 16, expect: dict | None = None):
        super().__init__()
        if batch_size < 1 or buffer_blocks < 1:
            raise ValueError("batch_size and buffer_blocks must be positive")
        self.path, self.expect = Path(path), expect
        self.batch_size, self.shuffle, self.seed = batch_size, shuffle, seed
        self.epoch, self.buffer_blocks = epoch, buffer_blocks
        cache = QueryCache(self.path, expect)  # checks provenance now, in the parent
        self.num_samples = len(cache)
        self._blocks = cache.blocks()
        self._cache: QueryCache | None = None

    def __getstate__(self) -> dict:
        # Workers get no open store: each opens its own on first use.
        return {**self.__dict__, "_cache": None}

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch's order (before creating the DataLoader iterator)."""
        self.epoch = epoch

    def worker_blocks(self, worker: int, num_workers: int) -> list[tuple[int, int, int]]:
        """This epoch's blocks of one worker, in reading order."""
        order = np.arange(len(self._blocks))
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(order)
        return [self._blocks[i] for i in order[worker::num_workers]]

    def __iter__(self) -> Iterator[CacheBatch]:
        info = torch.utils.data.get_worker_info()
        worker, num_workers = (0, 1) if info is None else (info.id, info.num_workers)
        if self._cache is None:
            self._cache = QueryCache(self.path, self.expect)  # per process, opened lazily
        rng = np.random.default_rng([self.seed, self.epoch, worker])
        blocks = self.worker_blocks(worker, num_workers)
        pending: list[tuple[Block, np.ndarray]] = []
        for i in range(0, len(blocks), self.buffer_blocks):
            loaded = [self._cache.block(*b) for b in blocks[i:i + self.buffer_blocks]]
            pool = [(j, s) for j, blk in enumerate(loaded) for s in range(len(blk))]
            if self.shuffle:
                pool = [pool[k] for k in rng.permutation(len(pool))]
            # Leftovers of the previous buffer come first, so batches stay full.
            items = [(blk, s) for blk, idx in pending for s in idx] + [
                (loaded[j], s) for j, s in pool]
            full = len(items) - len(items) % self.batch_size
            for b in range(0, full, self.batch_size):
                yield assemble(_group(items[b:b + self.batch_size]))
            pending = _group(items[full:])
        if pending:
            yield assemble(pending)


def _group(items: list[tuple[Block, int]]) -> list[tuple[Block, np.ndarray]]:
    """(block, sample) pairs -> one (block, sample indices) piece per block.

    A batch lists its samples block by block (in shuffled order within each), so a scene
    whose targets fall into one batch is stored in it once.
    """
    out: dict[int, tuple[Block, list[int]]] = {}
    for blk, s in items:
        out.setdefault(id(blk), (blk, []))[1].append(s)
    return [(blk, np.asarray(idx, dtype=np.int64)) for blk, idx in out.values()]


class RankedCacheDataset(CacheDataset):
    """``CacheDataset`` dealt over DDP ranks, with equal batch counts and a length in batches.

    Blocks go round-robin to the ``world_size * num_workers`` (rank, worker) streams. Ranks
    must run the same number of steps, so with ``equalize`` each worker stream stops at the
    shortest rank's count (at most ``world_size - 1`` batches per stream are left out of an
    epoch; validation keeps them). ``max_batches`` caps the batches of each rank per epoch.
    """

    def __init__(self, path: Path | str, batch_size: int, shuffle: bool, seed: int = 0,
                 expect: dict | None = None, num_workers: int = 0, equalize: bool = True,
                 max_batches: int | None = None):
        super().__init__(path, batch_size, shuffle=shuffle, seed=seed, expect=expect)
        self.num_workers, self.equalize, self.max_batches = num_workers, equalize, max_batches
        self.rank, self.world_size = 0, 1

    def worker_blocks(self, worker: int, num_workers: int) -> list[tuple[int, int, int]]:
        return super().worker_blocks(self.rank * num_workers + worker,
                                     self.world_size * num_workers)

    def _stream_batches(self, rank: int, worker: int, num_workers: int) -> int:
        stream = super().worker_blocks(rank * num_workers + worker, self.world_size * num_workers)
        return math.ceil(sum(stop - start for _, start, stop in stream) / self.batch_size)

    def worker_batches(self, worker: int, num_workers: int) -> int:
        """Batches one worker of this rank yields in this epoch."""
        ranks = range(self.world_size) if self.equalize else (self.rank,)
        count = min(self._stream_batches(r, worker, num_workers) for r in ranks)
        if self.max_batches is not None:
            count = min(count, math.ceil(self.max_batches / num_workers))
        return count

    def __len__(self) -> int:
        workers = max(1, self.num_workers)
        return sum(self.worker_batches(w, workers) for w in range(workers))

    def __iter__(self) -> Iterator[CacheBatch]:
        info = torch.utils.data.get_worker_info()
        worker, workers = (0, 1) if info is None else (info.id, info.num_workers)
        return itertools.islice(super().__iter__(), self.worker_batches(worker, workers))

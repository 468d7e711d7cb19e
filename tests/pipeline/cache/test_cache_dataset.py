"""Chunk-aligned training order: every sample once per epoch, seeded, across workers."""

from __future__ import annotations

from collections import Counter

import numpy as np
import torch
from torch.utils.data import DataLoader

from model.aggregation.batch import CacheBatch
from pipeline.cache.dataset import CacheDataset
from pipeline.cache.reader import QueryCache


def keys(batches) -> list[tuple[str, str]]:
    return [k for b in batches for k in zip(b.scenario_id, b.track_id, strict=True)]


def all_keys(store) -> list[tuple[str, str]]:
    cache = QueryCache(store)
    return keys([cache.read(np.arange(len(cache)))])


def test_each_sample_once_per_epoch_and_seeded(store):
    expected = all_keys(store)
    ds = CacheDataset(store, batch_size=8, seed=3, buffer_blocks=2)
    first = list(ds)
    assert Counter(keys(first)) == Counter(expected)
    assert all(len(b.track_id) == 8 for b in first[:-1]) and 0 < len(first[-1].track_id) <= 8
    assert keys(first) == keys(CacheDataset(store, batch_size=8, seed=3, buffer_blocks=2))
    assert keys(first) != keys(CacheDataset(store, batch_size=8, seed=4, buffer_blocks=2))
    ds.set_epoch(1)
    second = list(ds)
    assert Counter(keys(second)) == Counter(expected) and keys(second) != keys(first)
    in_order = CacheDataset(store, batch_size=5, shuffle=False)
    assert keys(in_order) == expected


def test_batches_are_valid_decoder_batches(store):
    for batch in CacheDataset(store, batch_size=16, seed=0):
        assert isinstance(batch, CacheBatch)
        inputs = batch.inputs
        assert inputs.mask_dst.all() and inputs.x_hist.dtype == torch.float32
        assert int(inputs.batch_target.max()) < inputs.num_scenes
        own = inputs.target_nbr[inputs.target_nbr >= 0]
        assert torch.equal(inputs.batch_nbr[own], inputs.batch_target[inputs.target_nbr >= 0])
        assert len(set(batch.scenario_id)) == inputs.num_scenes


def test_dataloader_workers(store):
    ds = CacheDataset(store, batch_size=8, seed=1, buffer_blocks=1)
    loader = DataLoader(ds, batch_size=None, num_workers=2)
    got = keys(loader)
    assert Counter(got) == Counter(all_keys(store))
    assert got == keys(DataLoader(ds, batch_size=None, num_workers=2))

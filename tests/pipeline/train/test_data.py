"""The per-epoch window budget of base training."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.train.data import EpochSubsetSampler


def test_each_epoch_takes_new_windows_until_all_were_seen():
    sampler = EpochSubsetSampler(size=10, limit=4, seed=3)
    epochs = [list(sampler) for _ in range(3)]
    assert [len(e) for e in epochs] == [4, 4, 4]
    # Epochs 0 and 1 are disjoint; epoch 2 wraps around and completes the pass.
    assert not set(epochs[0]) & set(epochs[1])
    assert set(epochs[0]) | set(epochs[1]) | set(epochs[2]) == set(range(10))


def test_set_epoch_replays_an_epoch_exactly():
    first = EpochSubsetSampler(size=50, limit=7, seed=1)
    runs = [list(first) for _ in range(4)]
    resumed = EpochSubsetSampler(size=50, limit=7, seed=1)
    resumed.set_epoch(2)
    assert list(resumed) == runs[2]
    assert list(EpochSubsetSampler(size=50, limit=7, seed=2)) != runs[0]


@pytest.mark.parametrize("limit", [0, 11])
def test_a_budget_outside_the_dataset_is_refused(limit):
    with pytest.raises(ValueError, match="limit must be in 1..10"):
        EpochSubsetSampler(size=10, limit=limit)


def test_groups_keep_each_shard_together():
    """With the shard of each window, an epoch reads each shard in one stretch (the reader
    decodes a shard at a time) and still covers other windows each epoch."""
    groups = np.repeat(np.arange(6), 20)  # 6 shards of 20 windows
    sampler = EpochSubsetSampler(size=120, limit=40, seed=5, groups=groups)
    epochs = [list(sampler) for _ in range(3)]
    for epoch in epochs:
        shards = groups[epoch]
        changes = int((shards[1:] != shards[:-1]).sum())
        assert changes <= 2, "each shard in one stretch: at most three shards per slice"
    assert sorted(i for e in epochs for i in e) == list(range(120))
    assert epochs[0] != sorted(epochs[0])  # shuffled within the shards
    replay = EpochSubsetSampler(size=120, limit=40, seed=5, groups=groups)
    replay.set_epoch(1)
    assert list(replay) == epochs[1]
    with pytest.raises(ValueError, match="groups has 3 entries for 120 windows"):
        EpochSubsetSampler(size=120, limit=40, groups=groups[:3])

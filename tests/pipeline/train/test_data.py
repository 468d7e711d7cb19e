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


def test_an_epoch_is_drawn_from_every_shard_and_read_a_block_of_shards_at_a_time():
    """With the shard of each window, an epoch's windows are a random draw from all shards
    (not one shard's), read ``open_groups`` shards at a time, each shard in one block."""
    groups = np.repeat(np.arange(12), 20)  # 12 shards of 20 windows
    sampler = EpochSubsetSampler(size=240, limit=60, seed=5, groups=groups, open_groups=4)
    epochs = [list(sampler) for _ in range(4)]
    for epoch in epochs:
        shards = groups[epoch]
        assert len(set(shards.tolist())) >= 10, "an epoch draws from (nearly) every shard"
        open_sets = [set()]
        for s in shards.tolist():
            if s not in open_sets[-1] and len(open_sets[-1]) == 4:
                open_sets.append(set())
            open_sets[-1].add(s)
        assert len(open_sets) == 3  # 12 shards, 4 open at a time
        assert sum(len(b) for b in open_sets) == len(set(shards.tolist())), "none reopened"
        first = shards[:15]
        assert len(set(first.tolist())) > 1, "a batch mixes the block's shards"
    assert sorted(i for e in epochs for i in e) == list(range(240))
    replay = EpochSubsetSampler(size=240, limit=60, seed=5, groups=groups, open_groups=4)
    replay.set_epoch(1)
    assert list(replay) == epochs[1]
    with pytest.raises(ValueError, match="groups has 3 entries for 240 windows"):
        EpochSubsetSampler(size=240, limit=60, groups=groups[:3])
    with pytest.raises(ValueError, match="open_groups must be at least 1"):
        EpochSubsetSampler(size=240, limit=60, groups=groups, open_groups=0)

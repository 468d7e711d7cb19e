"""The known-benign warnings are silenced around training; any other one still shows."""

from __future__ import annotations

import re
import warnings

import pytest

from pipeline.train.quiet import BENIGN, quiet_training

EXAMPLES = (
    "`isinstance(treespec, LeafSpec)` is deprecated, use `isinstance(treespec, TreeSpec)`",
    "Your `IterableDataset` has `__len__` defined. In combination with multi-process",
    "The number of training batches (4) is smaller than the logging interval Trainer(...)",
    "It is recommended to use `self.log('val_effective_modes', ..., sync_dist=True)` when",
)


def test_every_benign_warning_has_an_example_that_it_matches():
    assert len(EXAMPLES) == len(BENIGN)
    for (pattern, why), example in zip(BENIGN, EXAMPLES, strict=True):
        assert re.match(pattern, example) and why


@pytest.mark.parametrize("example", EXAMPLES)
def test_a_benign_warning_is_silenced(example):
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        with quiet_training():
            warnings.warn(example, UserWarning, stacklevel=1)
    assert seen == []


def test_a_real_warning_still_shows():
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        with quiet_training():
            warnings.warn("the loss is NaN", UserWarning, stacklevel=1)
            warnings.warn("It is recommended to use `self.log('val_minFDE'", UserWarning,
                          stacklevel=1)  # a metric the processes must reduce
    assert [str(w.message) for w in seen] == [
        "the loss is NaN", "It is recommended to use `self.log('val_minFDE'"]

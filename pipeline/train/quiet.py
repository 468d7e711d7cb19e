"""The libraries' known-benign warnings, each named and silenced around a training's fit.

Each one prints at every epoch or process and buries the progress bars; none of them says
anything about our runs. Any other warning still shows.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from contextlib import contextmanager

#: (the start of the message, as a regex; why it does not apply here)
BENIGN: tuple[tuple[str, str], ...] = (
    (r"`isinstance\(treespec, LeafSpec\)` is deprecated",
     "torch deprecates a check that Lightning's own pytree helper still makes"),
    (r"Your `IterableDataset` has `__len__` defined",
     "our iterable datasets deal each process its own batches (RankedCacheDataset, the "
     "window datasets), so their length is exact with any number of workers"),
    (r"The number of training batches \(\d+\) is smaller than the logging interval",
     "a short epoch (tests, tiny runs) still logs its epoch-end metrics"),
    (r"It is recommended to use `self.log\('val_(fde6_over_fde1|effective_modes|collapsed)'",
     "the collapse rule's metrics are computed from means already reduced over the "
     "processes, so every process logs the same value"),
)


@contextmanager
def quiet_training() -> Iterator[None]:
    """Inside: the ``BENIGN`` warnings are ignored, every other one is shown as usual."""
    with warnings.catch_warnings():
        for message, _why in BENIGN:
            warnings.filterwarnings("ignore", message=message)
        yield

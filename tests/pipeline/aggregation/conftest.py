"""The aggregation tests' fixtures (``aggregation_testing``)."""

from aggregation_testing import (  # noqa: F401
    base,
    cache_batch,
    frames,
    make_decoder,
    one_thread,
    variant,
)

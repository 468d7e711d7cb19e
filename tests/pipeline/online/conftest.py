"""The online-predictor tests' fixtures (``online_testing``)."""

from online_testing import aggregator, base, one_thread, record, variant  # noqa: F401

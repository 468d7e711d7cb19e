"""Fixtures of the aggregation tests (``tests/*/aggregation/conftest.py`` import them): a random
small base run on real scenarios' M frames.

The cache batch is built on the fly (``pipeline.aggregation.frames.assemble``), as the query
cache would hold it, from two real AV2 scenarios read in place.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import pytest
import torch
from shared_fixtures import require

from model.aggregation.batch import CacheBatch
from model.aggregation.checkpoint import init_from_base
from model.aggregation.decoder import AggregationDecoder
from model.qcnet.config import QCNetConfig
from model.qcnet.network import QCNet
from model.variant import V50_60, Variant
from pipeline.aggregation.frames import assemble, frame_batches
from pipeline.shards.scenario import load_scenario

# The smallest real scene, and a dense one with many scored tracks.
SCENARIOS = ("0a1e6f0a-1817-4a98-b02e-db8c9327d151", "ac61082e-002a-5928-8859-e80b6b80ea43")


@contextmanager
def single_thread() -> Iterator[None]:
    """One intra-op thread: on the 2 shared cores, two threads spinning against other jobs
    make these small ops far slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope="module", autouse=True)
def one_thread() -> Iterator[None]:
    with single_thread():
        yield


@pytest.fixture(scope="session")
def variant() -> Variant:
    return V50_60


@pytest.fixture(scope="session")
def base(variant: Variant) -> QCNet:
    require("av2-fixtures")
    torch.manual_seed(7)
    return QCNet(QCNetConfig.for_variant(variant, "small")).eval()


@pytest.fixture(scope="session")
def frames(variant: Variant, base: QCNet) -> list[dict]:
    val = require("av2-fixtures") / "val"
    return frame_batches([load_scenario(val / s) for s in SCENARIOS], variant)


@pytest.fixture(scope="session")
def cache_batch(base: QCNet, frames: list[dict], variant: Variant) -> CacheBatch:
    with single_thread():
        return assemble(base, frames, variant, SCENARIOS)


@pytest.fixture
def make_decoder(base: QCNet, variant: Variant):
    """``make_decoder(agg)``: an aggregation decoder initialised from the base, eval mode."""

    def factory(agg: str) -> AggregationDecoder:
        decoder = AggregationDecoder(base.config, agg, variant.horizon_slice(variant.latest_step))
        init_from_base(decoder, base.decoder.state_dict())
        return decoder.eval()

    return factory

"""Fixtures of the aggregation tests: a random small base run on real scenarios' M frames.

The cache batch is built on the fly (``model.aggregation.frames.assemble``), as the query
cache would hold it, from two real AV2 scenarios read in place.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import pytest
import torch
from qcnet_testing import PARITY_DIR

from model.aggregation.checkpoint import init_from_base
from model.aggregation.decoder import AggregationDecoder
from model.aggregation.frames import assemble, frame_batches
from model.config import QCNetConfig
from model.qcnet import QCNet
from pipeline.cache.batch import CacheBatch
from pipeline.config import V50_60, Variant
from pipeline.shards.scenario import load_scenario

AV2_FIXTURES = PARITY_DIR.parent / "av2-fixtures" / "val"
# The smallest real scene, and a dense one with many scored tracks.
SCENARIOS = ("0a1e6f0a-1817-4a98-b02e-db8c9327d151", "ac61082e-002a-5928-8859-e80b6b80ea43")


@contextmanager
def single_thread() -> Iterator[None]:
    """One intra-op thread: on the 2 shared cores, two threads spinning against other jobs
    make these small ops 10-50x slower."""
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
    if not AV2_FIXTURES.is_dir():
        pytest.skip(f"AV2 fixtures not found at {AV2_FIXTURES}")
    torch.manual_seed(7)
    return QCNet(QCNetConfig.for_variant(variant, "small")).eval()


@pytest.fixture(scope="session")
def frames(variant: Variant, base: QCNet) -> list[dict]:
    return frame_batches([load_scenario(AV2_FIXTURES / s) for s in SCENARIOS], variant)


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

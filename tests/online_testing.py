"""Fixtures of the online-predictor tests (``tests/*/online/conftest.py`` import them): a
random small base and an ``add`` aggregator."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch
from shared_fixtures import require

from model.aggregation.checkpoint import init_from_base
from model.aggregation.decoder import AggregationDecoder
from model.qcnet.config import QCNetConfig
from model.qcnet.network import QCNet
from model.variant import V50_60, Variant
from pipeline.shards.scenario import ScenarioRecord, load_scenario

SMALLEST = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


@pytest.fixture(scope="module", autouse=True)
def one_thread() -> Iterator[None]:
    """One intra-op thread: on the shared cores, more threads make these small ops slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def variant() -> Variant:
    return V50_60


@pytest.fixture(scope="session")
def base(variant: Variant) -> QCNet:
    torch.manual_seed(7)
    return QCNet(QCNetConfig.for_variant(variant, "small")).eval()


@pytest.fixture(scope="session")
def aggregator(base: QCNet, variant: Variant) -> AggregationDecoder:
    decoder = AggregationDecoder(base.config, "add", variant.horizon_slice(variant.latest_step))
    init_from_base(decoder, base.decoder.state_dict())
    return decoder.eval()


@pytest.fixture(scope="session")
def record() -> ScenarioRecord:
    return load_scenario(require("av2-fixtures") / "val" / SMALLEST)

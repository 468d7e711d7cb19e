"""Parity with the reference QCNet on the four real fixture scenarios (eval, CPU, float32)."""

from __future__ import annotations

import pytest
import torch
from qcnet_testing import SCENARIO_IDS

from model.qcnet.batch import collate

OUTPUT_KEYS = (
    "x_a", "x_pl", "mode_queries", "loc_propose", "scale_propose", "loc_refine",
    "scale_refine", "pi",
)


@pytest.fixture(scope="module")
def single_outputs(reference_model, features):
    """Outputs of each scenario run alone."""
    with torch.no_grad():
        return {sid: reference_model(collate([features(sid)])) for sid in SCENARIO_IDS}


@pytest.mark.parametrize("scenario_id", SCENARIO_IDS)
def test_matches_reference(scenario_id, single_outputs, expected):
    out = single_outputs[scenario_id]
    ref = expected(scenario_id)
    for key in OUTPUT_KEYS:
        actual = out[key]
        assert actual.dtype == torch.float32
        torch.testing.assert_close(
            actual,
            torch.from_numpy(ref[key]),
            atol=1e-4,
            rtol=1e-4,
            msg=lambda m, key=key: f"{key}: {m}",
        )


def test_agent_order_matches(features, expected):
    for sid in SCENARIO_IDS:
        assert list(features(sid)["agent__id"]) == list(expected(sid)["agent_id"])


def test_batched_scenes_match_single(reference_model, features, expected, single_outputs):
    """Searches and softmaxes stay within each scene: batching only reorders float sums."""
    scenes = [features(sid) for sid in SCENARIO_IDS]
    batch = collate(scenes)
    with torch.no_grad():
        out = reference_model(batch)
    agents = [len(s["agent__id"]) for s in scenes]
    polygons = [len(s["map_polygon__position"]) for s in scenes]
    for key in OUTPUT_KEYS:
        sizes = polygons if key == "x_pl" else agents
        for sid, part in zip(SCENARIO_IDS, out[key].split(sizes), strict=True):
            torch.testing.assert_close(part, single_outputs[sid][key], atol=1e-4, rtol=1e-4)
            ref = torch.from_numpy(expected(sid)[key])
            torch.testing.assert_close(part, ref, atol=1e-4, rtol=1e-4)

"""Parity with the public mmTransformer (decisionforce/mmTransformer) on the fixture scenes.

The fixture (``tests/fixtures/mmtrans-parity``, made by ``tools/mmtrans_parity.py``) holds
the public model's outputs on three hand-made AV1-like scenes with random weights.
"""

from __future__ import annotations

import hashlib
import re

import pytest
import torch

from model.mmtrans import MMTransformer, public_inputs
from model.mmtrans.keys import POSITIONAL_TABLE_KEY, UNUSED_PUBLIC_PREFIXES

from .mmtrans_testing import FIXTURE, load_public_state_dict

#: Our output field -> the fixture's name for it.
OUTPUTS = {
    "trajectories": "trajectories",
    "confidences": "confidences",
    "logits": "confidence_logits",
    "proposal_features": "proposal_features",
}


@pytest.fixture(scope="module")
def model() -> MMTransformer:
    net = MMTransformer()
    net.load_public_state_dict(load_public_state_dict())
    return net.eval()


@pytest.fixture(scope="module")
def inputs() -> dict:
    return torch.load(FIXTURE / "inputs.pt")


@pytest.fixture(scope="module")
def expected() -> dict:
    return torch.load(FIXTURE / "outputs.pt")


def run(model: MMTransformer, batch: dict):
    with torch.no_grad():
        return model(**public_inputs(batch))


def assert_matches(out, ref: dict) -> None:
    for ours, theirs in OUTPUTS.items():
        actual = getattr(out, ours)
        assert actual.dtype == torch.float32
        torch.testing.assert_close(actual, ref[theirs], atol=1e-4, rtol=0,
                                   msg=lambda m, k=ours: f"{k}: {m}")


def test_fixture_files_match_readme_hashes():
    readme = (FIXTURE / "README.md").read_text()
    listed = dict(re.findall(r"^- `([^`]+)` `([0-9a-f]{64})`$", readme, re.M))
    assert set(listed) == {"mmtrans_av1_random.pt.xz", "inputs.pt", "outputs.pt",
                           "state_dict_keys.tsv"}
    for name, digest in listed.items():
        assert hashlib.sha256((FIXTURE / name).read_bytes()).hexdigest() == digest, name


def test_every_public_key_is_mapped_or_documented_unused():
    public = load_public_state_dict()
    ours = MMTransformer().state_dict()
    dropped = [k for k in public if k.startswith(UNUSED_PUBLIC_PREFIXES)]
    assert POSITIONAL_TABLE_KEY not in public  # left out of the fixture to keep it small
    assert len(public) - len(dropped) == len(ours)
    assert sum(v.numel() for k, v in public.items() if k not in dropped) == \
        sum(v.numel() for v in ours.values())


def test_batch_matches_public(model, inputs, expected):
    """The three scenes padded into one batch, every row (padded agents too)."""
    assert_matches(run(model, inputs["batch"]), expected["batch"])


@pytest.mark.parametrize("index", range(3))
def test_each_scene_matches_public(model, inputs, expected, index):
    assert_matches(run(model, inputs["scenes"][index]), expected["scenes"][index])


def test_batching_changes_no_real_row(model, inputs):
    batched = run(model, inputs["batch"])
    for b, scene in enumerate(inputs["scenes"]):
        alone = run(model, scene)
        agents = int(scene["VALID_LEN"][0, 0])
        for name in OUTPUTS:
            torch.testing.assert_close(getattr(batched, name)[b, :agents],
                                       getattr(alone, name)[0, :agents], atol=1e-4, rtol=0)


def test_head_redecodes_the_proposal_features(model, inputs):
    out = run(model, inputs["batch"])
    with torch.no_grad():
        trajectories, logits = model.head(out.proposal_features)
    torch.testing.assert_close(trajectories, out.trajectories, atol=0, rtol=0)
    torch.testing.assert_close(logits, out.logits, atol=0, rtol=0)


def test_public_positional_table_is_checked():
    from model.mmtrans.transformer import sinusoidal_table

    state = load_public_state_dict()
    net = MMTransformer()
    net.load_public_state_dict({**state, POSITIONAL_TABLE_KEY: sinusoidal_table(5000, 128)})
    with pytest.raises(ValueError, match="sinusoidal"):
        net.load_public_state_dict({**state, POSITIONAL_TABLE_KEY: torch.zeros(5000, 128)})

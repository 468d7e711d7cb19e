"""Unit tests of ``model.mmtrans``: shapes, independence of padded rows, input checks, keys."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from model.mmtrans import (
    MMTransConfig,
    MMTransformer,
    convert_public_state_dict,
    lengths_to_mask,
    public_inputs,
    public_key,
)
from model.mmtrans.lane_subgraph import LaneSubgraph, lane_vectors
from model.mmtrans.transformer import MultiHeadAttention, TransformerDecoder

from .mmtrans_testing import FIXTURE, SMALL, random_scene, randomise


@pytest.fixture(scope="module")
def small() -> MMTransformer:
    torch.manual_seed(0)
    return randomise(MMTransformer(SMALL))


def forward(model: MMTransformer, scene: dict):
    with torch.no_grad():
        return model(**scene)


def test_output_shapes(small):
    c = SMALL
    out = forward(small, random_scene(c, batch=2, agents=4, lanes=5, points=7))
    assert out.trajectories.shape == (2, 4, c.num_modes, c.future_steps, 2)
    assert out.confidences.shape == out.logits.shape == (2, 4, c.num_modes)
    assert out.proposal_features.shape == (2, 4, c.num_modes, 2 * c.hidden_dim)
    torch.testing.assert_close(out.confidences.sum(-1), torch.ones(2, 4))


def test_module_shapes(small):
    c = SMALL
    lanes = torch.randn(2, 5, 7, c.lane_point_dim)
    assert lane_vectors(lanes).shape == (2, 5, 6, c.lane_vector_dim)
    assert small.map_aggregator.lane_subgraph(lanes).shape == (2, 5, c.lane_feature_dim)
    memory = small.map_aggregator.encode_lanes(lanes, torch.ones(2, 5, dtype=torch.bool))
    assert memory.shape == (2, 5, c.hidden_dim)
    history = torch.randn(2, 4, c.motion_steps, c.motion_dim)
    position = torch.randn(2, 4, c.position_dim)
    motion = small.motion_extractor(history, small.proposal_queries.weight, position)
    assert motion.shape == (2, 4, c.num_modes, c.hidden_dim)
    social = small.social_constructor(motion, position, torch.ones(2, 4, dtype=torch.bool))
    assert social.shape == (2, 4, c.hidden_dim)


def test_padded_neighbour_changes_no_other_agent(small):
    scene = random_scene(SMALL, batch=1, agents=4, lanes=3, seed=1)
    base = forward(small, scene)
    padded = {k: v.clone() for k, v in scene.items()}
    padded["history"] = torch.cat([scene["history"], torch.randn_like(scene["history"][:, :2])
                                   * 50], dim=1)
    padded["position"] = torch.cat([scene["position"], torch.full((1, 2, 2), 99.0)], dim=1)
    padded["agent_mask"] = torch.tensor([[True] * 4 + [False] * 2])
    out = forward(small, padded)
    for name in ("trajectories", "confidences", "logits", "proposal_features"):
        torch.testing.assert_close(getattr(out, name)[:, :4], getattr(base, name),
                                   atol=1e-5, rtol=1e-5)
    # An unmasked copy of the same rows does change the others (the mask is what counts).
    padded["agent_mask"][:] = True
    social = forward(small, padded).proposal_features[:, :4, :, :SMALL.hidden_dim]
    assert not torch.allclose(social, base.proposal_features[..., :SMALL.hidden_dim],
                              atol=1e-3)


def test_padded_lane_changes_nothing(small):
    scene = random_scene(SMALL, batch=2, agents=3, lanes=4, seed=2)
    base = forward(small, scene)
    padded = dict(scene)
    padded["lanes"] = torch.cat([torch.randn(2, 3, 10, SMALL.lane_point_dim) * 80,
                                 scene["lanes"]], dim=1)  # padding first: masks, not order
    padded["lane_mask"] = torch.tensor([[False] * 3 + [True] * 4] * 2)
    out = forward(small, padded)
    for name in ("trajectories", "confidences", "logits", "proposal_features"):
        torch.testing.assert_close(getattr(out, name), getattr(base, name), atol=1e-5, rtol=1e-5)


def test_scenes_of_a_batch_are_independent(small):
    one = random_scene(SMALL, batch=1, agents=3, lanes=4, seed=3)
    other = random_scene(SMALL, batch=1, agents=3, lanes=4, seed=4)
    both = {k: torch.cat([one[k], other[k]]) for k in one}
    torch.testing.assert_close(forward(small, both).logits[:1], forward(small, one).logits,
                               atol=1e-5, rtol=1e-5)


def test_lanes_are_encoded_independently():
    torch.manual_seed(5)
    subgraph = randomise(LaneSubgraph(SMALL))
    lanes = torch.randn(1, 4, 10, SMALL.lane_point_dim)
    changed = lanes.clone()
    changed[0, 2] = 100.0
    with torch.no_grad():
        a, b = subgraph(lanes), subgraph(changed)
    torch.testing.assert_close(a[0, [0, 1, 3]], b[0, [0, 1, 3]])
    assert not torch.allclose(a[0, 2], b[0, 2])


def test_attention_masks_keys_and_survives_an_all_masked_row():
    torch.manual_seed(6)
    attn = randomise(MultiHeadAttention(12, 3, 0.0))
    q, k = torch.randn(2, 5, 12), torch.randn(2, 7, 12)
    mask = torch.tensor([[True] * 4 + [False] * 3, [False] * 7])
    with torch.no_grad():
        out = attn(q, k, k, mask)
        garbage = k.clone()
        garbage[0, 4:] = 1e3
        torch.testing.assert_close(attn(q, garbage, garbage, mask)[0], out[0])
        # Every key masked: uniform weights over all of them (the public -1e9 fill), not NaN.
        uniform = attn.to_out(attn.to_v(k[1]).mean(0)).expand(5, -1)
    torch.testing.assert_close(out[1], uniform, atol=1e-5, rtol=1e-5)


def test_decoder_broadcasts_shared_memory():
    """Memory [B, 1, L, D] serves queries [B, A, K, D] as a repeated copy would."""
    torch.manual_seed(7)
    decoder = randomise(TransformerDecoder(1, 12, 20, 3, 0.0))
    x, memory = torch.randn(2, 3, 4, 12), torch.randn(2, 1, 6, 12)
    mask = torch.tensor([[True] * 6, [True] * 4 + [False] * 2])[:, None]
    with torch.no_grad():
        shared = decoder(x, memory, mask)
        repeated = decoder(x, memory.expand(-1, 3, -1, -1).contiguous(), mask.expand(-1, 3, -1))
    torch.testing.assert_close(shared, repeated, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("field,value,message", [
    ("history", torch.zeros(1, 3, 4, 4), "history"),            # T - 1 = 5 steps expected
    ("history", torch.zeros(1, 3, 5, 3), "history"),            # 4 channels expected
    ("history", torch.zeros(3, 5, 4), "history"),               # batch axis missing
    ("position", torch.zeros(1, 2, 2), "position"),             # agent count differs
    ("lanes", torch.zeros(1, 4, 10, 4), "lanes"),               # 5 point channels expected
    ("lanes", torch.zeros(1, 4, 1, 5), "lanes"),                # a lane needs two points
    ("lanes", torch.zeros(2, 4, 10, 5), "lanes"),               # batch size differs
    ("agent_mask", torch.ones(1, 3), "agent_mask"),             # not bool
    ("agent_mask", torch.ones(1, 4, dtype=torch.bool), "agent_mask"),
    ("lane_mask", torch.ones(1, 3, dtype=torch.bool), "lane_mask"),
    ("lane_mask", torch.ones(1, 4, dtype=torch.int64), "lane_mask"),
])
def test_bad_inputs_are_rejected(small, field, value, message):
    scene = random_scene(SMALL, batch=1, agents=3, lanes=4)
    scene[field] = value
    with pytest.raises(ValueError, match=message):
        forward(small, scene)


def test_lengths_to_mask_and_public_inputs():
    assert lengths_to_mask(torch.tensor([2, 0, 3]), 3).tolist() == [
        [True, True, False], [False, False, False], [True, True, True]]
    batch = {"HISTORY": torch.zeros(2, 3, 19, 4), "POS": torch.zeros(2, 3, 2),
             "LANE": torch.zeros(2, 5, 10, 5), "VALID_LEN": torch.tensor([[3, 5], [1, 2]])}
    kwargs = public_inputs(batch)
    assert kwargs["agent_mask"].tolist() == [[True] * 3, [True, False, False]]
    assert kwargs["lane_mask"].sum(1).tolist() == [5, 2]


def test_config_from_the_released_public_config():
    released = {  # config/demo.py's `model` dict at the fixture's commit
        "type": "stacked_transformer", "history_num_frames": 20, "future_num_frames": 30,
        "in_channels": 4, "lane_channels": 7, "out_channels": 60, "K": 6, "increasetime": 3,
        "queries": 6, "num_guesses": 6, "queries_dim": 64, "enc_dim": 64, "aux_task": False,
        "subgraph_width": 32, "num_subgraph_layres": 2, "lane_length": 10,
    }
    assert MMTransConfig.from_public(released) == MMTransConfig()
    with pytest.raises(ValueError, match="enc_dim"):
        MMTransConfig.from_public({**released, "enc_dim": 32})
    with pytest.raises(ValueError, match="out_channels"):
        MMTransConfig.from_public({**released, "out_channels": 50})
    with pytest.raises(ValueError, match="num_heads"):
        dataclasses.replace(MMTransConfig(), num_heads=3)


def test_parameter_count_of_the_released_config():
    model = MMTransformer()
    assert sum(p.numel() for p in model.parameters()) == 2_208_989


def test_key_mapping_is_one_to_one_onto_ours():
    rows = (FIXTURE / "state_dict_keys.tsv").read_text().splitlines()[1:]
    public = [row.split("\t")[0] for row in rows]
    mapped = [public_key(k) for k in public]
    kept = [m for m in mapped if m is not None]
    assert len(kept) == len(set(kept))
    assert set(kept) == set(MMTransformer().state_dict())
    assert public_key("stacked_transformer.lane_dec.layers.1.sublayer.1.norm.bias") == \
        "map_aggregator.decoder.layers.1.cross_attn_norm.bias"
    assert public_key("stacked_transformer.lane_enc.layers.1.sublayer.1.norm.bias") == \
        "map_aggregator.encoder.layers.1.feed_forward_norm.bias"
    assert public_key("stacked_transformer.hist_tf.decoder.layers.0.src_attn.linears.3.weight") \
        == "motion_extractor.decoder.layers.0.cross_attn.to_out.weight"


@pytest.mark.parametrize("key", [
    "stacked_transformer.lane_enc.layers.0.src_attn.linears.0.weight",  # no cross-attn there
    "stacked_transformer.social_enc.layers.0.sublayer.2.norm.weight",   # encoders have two
    "stacked_transformer.hist_tf.encoder.layers.0.self_attn.linears.4.weight",
    "stacked_transformer.unknown.weight",
    "module.subgraph.layer_seq.lmlp_0.mlp.0.weight",
])
def test_unknown_public_keys_are_rejected(key):
    with pytest.raises(KeyError):
        public_key(key)
    with pytest.raises(ValueError, match="not keys of the public"):
        convert_public_state_dict({key: torch.zeros(1)})

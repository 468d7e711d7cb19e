"""The decoder runs on its own inputs: separately from the encoder, on cached tensors."""

from __future__ import annotations

import torch
from qcnet_testing import AUSTIN

from model.qcnet.batch import collate
from model.qcnet.modules.decoder import DecoderInputs


def test_encoder_and_decoder_can_run_separately(reference_model, features):
    batch = collate([features(AUSTIN)])
    with torch.no_grad():
        full = reference_model(batch)
        scene = reference_model.encoder(batch)
        decoder = reference_model.decoder
        inputs = DecoderInputs.from_scene(batch, scene, reference_model.config)
        split = decoder.decode(inputs, decoder.build_graph(inputs))
    for key, value in split.items():
        torch.testing.assert_close(value, full[key], atol=0, rtol=0)


def test_decoder_on_cached_subset_of_targets(reference_model, features):
    """Decoding a few targets from cached tensors, with every agent as neighbour."""
    batch = collate([features(AUSTIN)])
    with torch.no_grad():
        full = reference_model(batch)
        inputs = DecoderInputs.from_scene(
            batch, {"x_a": full["x_a"], "x_pl": full["x_pl"]}, reference_model.config
        )
        targets = torch.tensor([3, 0, 37])
        subset = inputs.select(targets)
        decoder = reference_model.decoder
        out = decoder.decode(subset, decoder.build_graph(subset))
    for key, value in out.items():
        torch.testing.assert_close(value, full[key][targets], atol=1e-4, rtol=1e-4)


def test_idle_targets_share_one_decoding(reference_model, features):
    """Agents with nothing to predict get no messages: the shortcut equals full decoding."""
    batch = collate([features(AUSTIN)])
    with torch.no_grad():
        scene = reference_model.encoder(batch)
        out = reference_model.decoder(batch, scene)
        inputs = DecoderInputs.from_scene(batch, scene, reference_model.config)
        decoder = reference_model.decoder
        plain = decoder.decode(inputs, decoder.build_graph(inputs))
    idle = ~inputs.mask_dst
    assert idle.sum() > 1
    for key, value in plain.items():
        torch.testing.assert_close(out[key], value, atol=1e-6, rtol=1e-6)
        torch.testing.assert_close(value[idle], value[idle][:1].expand_as(value[idle]))

"""The aggregation decoder: identity with the base, the three aggregations, frame masks."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from model.aggregation.decoder import AGGREGATIONS, AggregationDecoder
from model.aggregation.losses import aggregation_loss

OUTPUT_KEYS = ("loc_propose", "scale_propose", "loc_refine", "scale_refine")


def with_queries(batch, queries, frame_mask=None):
    return dataclasses.replace(batch, mode_queries=queries,
                               frame_mask=batch.frame_mask if frame_mask is None else frame_mask)


def activate(decoder: AggregationDecoder) -> AggregationDecoder:
    """Give cross_attn's zero-initialised residual branches unit gains (a trained layer)."""
    if decoder.agg == "cross_attn":
        for norm in (decoder.agg_attn_layer.attn_postnorm, decoder.agg_attn_layer.ff_postnorm):
            torch.nn.init.ones_(norm.weight)
    return decoder


def base_reference(base, batch, horizon):
    with torch.no_grad():
        ref = base.decoder.decode(batch.inputs, base.decoder.build_graph(batch.inputs))
    return {k: (v[:, :, horizon] if k in OUTPUT_KEYS else v) for k, v in ref.items()}


@pytest.mark.parametrize("agg", ["add", "cross_attn"])
def test_starts_as_the_base_decoder(agg, make_decoder, base, cache_batch, variant):
    """add with zeroed queries, and cross_attn with any queries (zero-initialised residual
    branches), reproduce the base decoder exactly on the same inputs."""
    decoder = make_decoder(agg)
    queries = torch.zeros_like(cache_batch.mode_queries)
    if agg == "cross_attn":
        queries = torch.randn_like(queries)
    with torch.no_grad():
        out = decoder(with_queries(cache_batch, queries))
    ref = base_reference(base, cache_batch, variant.horizon_slice(variant.latest_step))
    assert set(out) == set(ref)
    for key in ref:
        assert torch.equal(out[key], ref[key]), key


def test_cached_inputs_reproduce_the_latest_frame(make_decoder, cache_batch):
    """The decoder on a cache batch's inputs gives the base's latest-frame predictions, which
    the batch caches as its last frame (the base ran on the whole scene there)."""
    zero = with_queries(cache_batch, torch.zeros_like(cache_batch.mode_queries))
    with torch.no_grad():
        out = make_decoder("add")(zero)
    assert cache_batch.frame_mask[:, -1].all()
    torch.testing.assert_close(out["loc_refine"], cache_batch.traj[:, -1], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(out["pi"], cache_batch.pi[:, -1], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(out["mode_queries"], cache_batch.mode_queries[:, -1],
                               atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("agg", AGGREGATIONS)
def test_forward_backward_and_queries_matter(agg, make_decoder, cache_batch, variant):
    decoder = activate(make_decoder(agg))
    out = decoder(cache_batch)
    b, k = cache_batch.frame_mask.shape[0], decoder.config.num_modes
    assert out["loc_refine"].shape == (b, k, variant.eval_steps, 2)
    assert out["pi"].shape == (b, k)
    loss = aggregation_loss(out, cache_batch.gt, cache_batch.gt_mask)["total"]
    assert torch.isfinite(loss)
    loss.backward()
    no_grad = [n for n, p in decoder.named_parameters() if p.grad is None]
    assert not no_grad, no_grad
    if agg == "cross_attn":
        assert decoder.agg_attn_layer.to_k.weight.grad.abs().sum() > 0

    with torch.no_grad():
        other = decoder(with_queries(cache_batch, torch.randn_like(cache_batch.mode_queries)))
    # The queries enter the refinement only: the proposal stays, the refined output moves.
    assert torch.equal(other["loc_propose"], out["loc_propose"].detach())
    assert not torch.allclose(other["loc_refine"], out["loc_refine"].detach())


@pytest.mark.parametrize("agg", AGGREGATIONS)
def test_masked_frames_do_not_contribute(agg, make_decoder, cache_batch):
    decoder = activate(make_decoder(agg))
    gen = torch.Generator().manual_seed(0)
    mask = torch.rand(cache_batch.frame_mask.shape, generator=gen) < 0.5
    mask[:, -1] = True
    queries = cache_batch.mode_queries
    garbage = torch.where(mask[:, :, None, None], queries, float("nan"))
    zeroed = torch.where(mask[:, :, None, None], queries, 0.0)
    with torch.no_grad():
        a = decoder(with_queries(cache_batch, garbage, mask))
        b = decoder(with_queries(cache_batch, zeroed, mask))
        full = decoder(with_queries(cache_batch, queries, torch.ones_like(mask)))
    for key in a:
        assert torch.equal(a[key], b[key]), key
    assert not torch.allclose(a["loc_refine"], full["loc_refine"])


def test_add_and_mean_formulas(make_decoder):
    gen = torch.Generator().manual_seed(1)
    m = torch.randn(3, 6, 64, generator=gen)
    queries = torch.randn(3, 4, 6, 64, generator=gen)
    mask = torch.tensor([[1, 1, 1, 1], [0, 1, 0, 1], [0, 0, 0, 0]], dtype=torch.bool)
    kept = (queries * mask[:, :, None, None]).sum(1)
    count = mask.sum(1).clamp(min=1)[:, None, None]
    torch.testing.assert_close(make_decoder("add").aggregate(m, queries, mask), m + kept)
    torch.testing.assert_close(make_decoder("mean").aggregate(m, queries, mask), m + kept / count)


def test_unknown_aggregation_is_refused(base, variant):
    with pytest.raises(ValueError, match="unknown aggregation"):
        AggregationDecoder(base.config, "max", variant.horizon_slice(variant.latest_step))


def test_cross_attn_init_choice(make_decoder, base, variant):
    from model.aggregation.decoder import AggregationDecoder
    horizon = variant.horizon_slice(variant.latest_step)
    zero = AggregationDecoder(base.config, "cross_attn", horizon)
    standard = AggregationDecoder(base.config, "cross_attn", horizon, zero_init=False)
    for branch in ("attn_postnorm", "ff_postnorm"):
        assert not getattr(zero.agg_attn_layer, branch).weight.any()
        assert (getattr(standard.agg_attn_layer, branch).weight == 1).all()


def propose_decoder(base, variant, **options) -> AggregationDecoder:
    from model.aggregation.checkpoint import init_from_base
    decoder = AggregationDecoder(base.config, "add", variant.horizon_slice(variant.latest_step),
                                 inject="propose", **options)
    init_from_base(decoder, base.decoder.state_dict())
    return decoder.eval()


def test_propose_starts_as_refine_and_its_frames_move_the_proposal(make_decoder, base,
                                                                   cache_batch, variant):
    decoder = propose_decoder(base, variant)
    with torch.no_grad():
        out = decoder(cache_batch)
        refine = make_decoder("add")(cache_batch)
    for key in out:  # the projection starts at zero: the same decoder as refine's
        assert torch.equal(out[key], refine[key]), key
    with torch.no_grad():
        torch.nn.init.normal_(decoder.agg_propose_proj.weight, std=0.05)  # a trained map
        moved = decoder(cache_batch)
        other = decoder(with_queries(cache_batch, torch.randn_like(cache_batch.mode_queries)))
    assert not torch.allclose(moved["loc_propose"], out["loc_propose"])
    assert not torch.allclose(other["loc_propose"], moved["loc_propose"])
    loss = aggregation_loss(decoder.train()(cache_batch), cache_batch.gt, cache_batch.gt_mask)
    loss["total"].backward()
    assert decoder.agg_propose_proj.weight.grad.abs().sum() > 0


def test_propose_ignores_masked_frames(base, cache_batch, variant):
    decoder = propose_decoder(base, variant)
    with torch.no_grad():
        torch.nn.init.normal_(decoder.agg_propose_proj.weight, std=0.05)
        mask = cache_batch.frame_mask.clone()
        mask[:, :-2] = False
        garbage = torch.where(mask[:, :, None, None], cache_batch.mode_queries, float("nan"))
        a = decoder(with_queries(cache_batch, garbage, mask))
        b = decoder(with_queries(cache_batch, cache_batch.mode_queries, mask))
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_frame_dropout_masks_earlier_frames_in_training_only(make_decoder, base, variant):
    decoder = AggregationDecoder(base.config, "add", variant.horizon_slice(variant.latest_step),
                                 frame_dropout=0.5)
    mask = torch.ones(4000, 10, dtype=torch.bool)
    torch.manual_seed(0)
    dropped = decoder.drop_frames(mask)
    assert dropped[:, -1].all()  # the latest frame is never masked
    assert abs((~dropped[:, :-1]).float().mean().item() - 0.5) < 0.02
    torch.manual_seed(0)
    assert torch.equal(decoder.drop_frames(mask), dropped)  # the seed fixes the masks
    never = mask.clone()
    never[:, :5] = False
    assert not (decoder.drop_frames(never) & ~never).any()  # absent frames stay absent


def test_frame_dropout_leaves_inference_alone(base, cache_batch, variant):
    horizon = variant.horizon_slice(variant.latest_step)
    plain = AggregationDecoder(base.config, "add", horizon)
    dropout = AggregationDecoder(base.config, "add", horizon, frame_dropout=0.5)
    dropout.load_state_dict(plain.state_dict())
    for module in dropout.modules():  # only the frame masks differ between train and eval
        if isinstance(module, torch.nn.Dropout):
            module.p = 0.0
    with torch.no_grad():
        a, b = plain.eval()(cache_batch), dropout.eval()(cache_batch)
        torch.manual_seed(3)
        trained = dropout.train()(cache_batch)
        torch.manual_seed(3)
        masked = with_queries(cache_batch, cache_batch.mode_queries,
                              dropout.drop_frames(cache_batch.frame_mask))
        expected = dropout.eval()(masked)
    for key in a:
        assert torch.equal(a[key], b[key]), key
        torch.testing.assert_close(trained[key], expected[key])
    assert not torch.allclose(trained["loc_refine"], b["loc_refine"])


@pytest.mark.parametrize("options,match", [({"inject": "both"}, "unknown injection"),
                                           ({"frame_dropout": 1.0}, "frame_dropout"),
                                           ({"frame_dropout": -0.1}, "frame_dropout")])
def test_bad_injection_options_are_refused(base, variant, options, match):
    with pytest.raises(ValueError, match=match):
        AggregationDecoder(base.config, "add", variant.horizon_slice(variant.latest_step),
                           **options)

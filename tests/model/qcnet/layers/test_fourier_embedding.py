"""FourierEmbedding against the spec's per-dimension formula."""

from __future__ import annotations

import math

import torch

from model.qcnet.layers.fourier_embedding import FourierEmbedding


def per_dimension(fe: FourierEmbedding, c: torch.Tensor, cats) -> torch.Tensor:
    parts = []
    for i, mlp in enumerate(fe.mlps):
        theta = c[:, i : i + 1] * fe.freqs.weight[i] * 2 * math.pi
        parts.append(mlp(torch.cat([theta.cos(), theta.sin(), c[:, i : i + 1]], dim=-1)))
    x = torch.stack(parts).sum(0)
    if cats:
        x = x + torch.stack(cats).sum(0)
    return fe.to_out(x)


def test_matches_per_dimension_mlps_including_blocks():
    torch.manual_seed(0)
    fe = FourierEmbedding(3, 32, 8)
    torch.nn.init.normal_(fe.freqs.weight)
    c = torch.randn(5000, 3) * 20  # more rows than one block
    cat = torch.randn(5000, 32)
    torch.testing.assert_close(fe(c, [cat]), per_dimension(fe, c, [cat]), atol=1e-5, rtol=1e-5)


def test_categorical_only():
    fe = FourierEmbedding(0, 16, 4)
    a, b = torch.randn(7, 16), torch.randn(7, 16)
    torch.testing.assert_close(fe(None, [a, b]), fe.to_out(a + b))
    assert [n for n, _ in fe.named_parameters()] == [
        "to_out.0.weight", "to_out.0.bias", "to_out.2.weight", "to_out.2.bias",
    ]


def test_repeated_dims_give_the_same_embedding():
    torch.manual_seed(2)
    fe = FourierEmbedding(4, 32, 8)
    c = torch.randn(9000, 4) * 5
    c[:, 3] = torch.randint(-10, 0, (9000,)).float()  # a time offset
    c[:, 0] = c[:, 0].round()  # many repeats
    with torch.no_grad():
        plain = fe(c)
        torch.testing.assert_close(fe(c, repeated_dims=(0, 3)), plain, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(fe(c, repeated_dims=(0, 1, 2, 3)), plain, atol=1e-5, rtol=1e-5)
    # With gradients wanted for the raw inputs, nothing is de-duplicated.
    c.requires_grad_()
    fe(c, repeated_dims=(0,)).sum().backward()
    assert c.grad is not None and c.grad.abs().sum() > 0

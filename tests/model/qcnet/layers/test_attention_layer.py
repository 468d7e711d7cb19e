"""AttentionLayer against a dense per-destination reference."""

from __future__ import annotations

import torch

from model.qcnet.layers.attention_layer import AttentionLayer


def dense_reference(layer: AttentionLayer, x_src, x_dst, edges, r):
    """Per destination: softmax over its incoming edges, written out plainly."""
    src = layer.attn_prenorm_x_src(x_src)
    dst = layer.attn_prenorm_x_dst(x_dst) if layer.bipartite else src
    base = x_dst if layer.bipartite else x_src
    r = layer.attn_prenorm_r(r) if layer.has_pos_emb else None
    heads, dim = layer.num_heads, layer.head_dim
    rows = []
    for i in range(dst.shape[0]):
        sel = (edges[1] == i).nonzero().view(-1)
        q = layer.to_q(dst[i]).view(heads, dim)
        if sel.numel():
            k = layer.to_k(src[edges[0, sel]])
            v = layer.to_v(src[edges[0, sel]])
            if r is not None:
                k, v = k + layer.to_k_r(r[sel]), v + layer.to_v_r(r[sel])
            k, v = k.view(-1, heads, dim), v.view(-1, heads, dim)
            attn = torch.softmax((k * q).sum(-1) * dim**-0.5, dim=0)  # [e, heads]
            agg = (attn.unsqueeze(-1) * v).sum(0).reshape(-1)
        else:
            agg = torch.zeros(heads * dim)
        gate = torch.sigmoid(layer.to_g(torch.cat([agg, dst[i]])))
        rows.append(agg + gate * (layer.to_s(dst[i]) - agg))
    x = base + layer.attn_postnorm(layer.to_out(torch.stack(rows)))
    return x + layer.ff_postnorm(layer.ff_mlp(layer.ff_prenorm(x)))


def test_bipartite_with_replicas_and_isolated_destinations(monkeypatch):
    import model.qcnet.layers.attention_layer as module

    monkeypatch.setattr(module, "_BLOCK_EDGES", 16)  # several edge blocks
    torch.manual_seed(0)
    layer = AttentionLayer(32, 4, 8, 0.0, bipartite=True, has_pos_emb=True).eval()
    x_src, x_dst = torch.randn(9, 32), torch.randn(6, 3, 32)  # 6 nodes, 3 replicas each
    edges = torch.stack([torch.randint(0, 9, (70,)), torch.randint(0, 5, (70,))])  # node 5 idle
    r = torch.randn(70, 32)
    with torch.no_grad():
        out = layer(x_src, x_dst, edges, r)
        cached = layer(x_src, x_dst, edges, layer.project_r(r))
        for k in range(3):
            ref = dense_reference(layer, x_src, x_dst[:, k], edges, r)
            torch.testing.assert_close(out[:, k], ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(cached, out)


def test_non_bipartite_shares_prenorm():
    torch.manual_seed(1)
    layer = AttentionLayer(16, 2, 8, 0.0, bipartite=False, has_pos_emb=False).eval()
    assert layer.attn_prenorm_x_dst is layer.attn_prenorm_x_src
    keys = list(layer.state_dict())
    assert "attn_prenorm_x_dst.weight" in keys and "to_k_r.weight" not in keys
    assert len(keys) == 25
    x = torch.randn(7, 16)
    edges = torch.tensor([[0, 1, 2, 3, 3], [1, 1, 0, 0, 3]])
    with torch.no_grad():
        torch.testing.assert_close(
            layer(x, None, edges), dense_reference(layer, x, x, edges, None), atol=1e-5, rtol=1e-5
        )


def test_update_is_the_forward_at_some_destinations():
    torch.manual_seed(2)
    layer = AttentionLayer(16, 2, 8, 0.0, bipartite=False, has_pos_emb=True).eval()
    x, r = torch.randn(9, 16), torch.randn(20, 16)
    edges = torch.stack([torch.randint(0, 9, (20,)), torch.randint(0, 9, (20,))])
    nodes = torch.tensor([1, 4, 8])
    into = torch.isin(edges[1], nodes)
    local = torch.full((9,), -1).index_put_((nodes,), torch.arange(3))
    with torch.no_grad():
        whole = layer(x, None, edges, r)
        some = layer.update(x, nodes, torch.stack([edges[0, into], local[edges[1, into]]]),
                            r[into])
    torch.testing.assert_close(some, whole[nodes], atol=1e-6, rtol=1e-6)

"""Map encoder: points -> polygons -> polygons (spec section 3)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from model.geometry import angle_between, norm2d, unit_vector, wrap_angle
from model.qcnet.config import (
    NUM_PL2PL_TYPES,
    NUM_POINT_SIDES,
    NUM_POINT_TYPES,
    NUM_POLYGON_INTERSECTIONS,
    NUM_POLYGON_TYPES,
    QCNetConfig,
)
from model.qcnet.graph import MAX_NEIGHBORS, coalesce_max, radius_graph
from model.qcnet.layers import AttentionLayer, FourierEmbedding


def relative_pose(
    pos_src: Tensor, orient_src: Tensor, pos_dst: Tensor, orient_dst: Tensor
) -> Tensor:
    """Edge features ``[dist, angle(u_dst, p_src - p_dst), wrap(o_src - o_dst)]`` -> [E, 3].

    All inputs are already gathered per edge: positions [E, 2], orientations [E].
    """
    rel = pos_src - pos_dst
    return torch.stack(
        [
            norm2d(rel),
            angle_between(unit_vector(orient_dst), rel),
            wrap_angle(orient_src - orient_dst),
        ],
        dim=-1,
    )


class MapEncoder(nn.Module):
    """Embeds map points and polygons and runs point->polygon, polygon->polygon attention."""

    def __init__(self, config: QCNetConfig) -> None:
        super().__init__()
        h, b = config.hidden_dim, config.num_freq_bands
        self.config = config
        self.type_pt_emb = nn.Embedding(NUM_POINT_TYPES, h)
        self.side_pt_emb = nn.Embedding(NUM_POINT_SIDES, h)
        self.type_pl_emb = nn.Embedding(NUM_POLYGON_TYPES, h)
        self.int_pl_emb = nn.Embedding(NUM_POLYGON_INTERSECTIONS, h)
        self.type_pl2pl_emb = nn.Embedding(NUM_PL2PL_TYPES, h)
        self.x_pt_emb = FourierEmbedding(1, h, b)
        self.x_pl_emb = FourierEmbedding(0, h, b)
        self.r_pt2pl_emb = FourierEmbedding(3, h, b)
        self.r_pl2pl_emb = FourierEmbedding(3, h, b)

        def layer(bipartite: bool) -> AttentionLayer:
            return AttentionLayer(
                h, config.num_heads, config.head_dim, config.dropout, bipartite, True
            )

        self.pt2pl_layers = nn.ModuleList(layer(True) for _ in range(config.num_map_layers))
        self.pl2pl_layers = nn.ModuleList(layer(False) for _ in range(config.num_map_layers))

    def forward(self, batch: dict) -> Tensor:
        """Batch (see ``model.qcnet.batch.collate``) -> polygon encodings ``x_pl`` [P, H]."""
        pos_pt = batch["map_point__position"][:, :2]
        orient_pt = batch["map_point__orientation"]
        pos_pl = batch["map_polygon__position"][:, :2]
        orient_pl = batch["map_polygon__orientation"]
        num_pl = pos_pl.shape[0]

        x_pt = self.x_pt_emb(
            batch["map_point__magnitude"].unsqueeze(-1),
            [
                self.type_pt_emb(batch["map_point__type"].long()),
                self.side_pt_emb(batch["map_point__side"].long()),
            ],
        )
        x_pl = self.x_pl_emb(
            None,
            [
                self.type_pl_emb(batch["map_polygon__type"].long()),
                self.int_pl_emb(batch["map_polygon__is_intersection"].long()),
            ],
        )

        edge_index_pt2pl = batch["map_point__to__map_polygon__edge_index"]
        j, i = edge_index_pt2pl[0], edge_index_pt2pl[1]
        r_pt2pl = self.r_pt2pl_emb(
            relative_pose(pos_pt[j], orient_pt[j], pos_pl[i], orient_pl[i])
        )

        edge_index_radius = radius_graph(
            pos_pl, batch["map_polygon__batch"], batch["num_scenes"],
            self.config.pl2pl_radius, MAX_NEIGHBORS,
        )
        edge_index_topo = batch["map_polygon__to__map_polygon__edge_index"]
        edge_index_pl2pl, type_pl2pl = coalesce_max(
            torch.cat([edge_index_radius, edge_index_topo], dim=1),
            torch.cat(
                [
                    edge_index_radius.new_zeros(edge_index_radius.shape[1]),
                    batch["map_polygon__to__map_polygon__type"].long(),
                ]
            ),
            num_pl,
        )
        j, i = edge_index_pl2pl[0], edge_index_pl2pl[1]
        r_pl2pl = self.r_pl2pl_emb(
            relative_pose(pos_pl[j], orient_pl[j], pos_pl[i], orient_pl[i]),
            [self.type_pl2pl_emb(type_pl2pl)],
            repeated_dims=(0,),  # both directions of a pair share the distance
        )

        for pt2pl, pl2pl in zip(self.pt2pl_layers, self.pl2pl_layers, strict=True):
            x_pl = pt2pl(x_pt, x_pl, edge_index_pt2pl, r_pt2pl)
            x_pl = pl2pl(x_pl, None, edge_index_pl2pl, r_pl2pl)
        return x_pl

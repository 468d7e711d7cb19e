"""collate: concatenation, offsets and scene indices."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.qcnet.batch import collate, to_device


def test_collate_offsets_and_batch_vectors(make_scene):
    scenes = [make_scene(0, 3, 4, 12, 5), make_scene(1, 5, 2, 12, 5)]
    batch = collate(scenes)
    assert batch["num_scenes"] == 2
    assert batch["agent__batch"].tolist() == [0] * 3 + [1] * 5
    assert batch["map_polygon__batch"].tolist() == [0] * 4 + [1] * 2
    assert batch["map_point__batch"].tolist() == [0] * 16 + [1] * 8
    assert batch["agent__position"].shape == (8, 12, 3)
    assert batch["agent__id"] == [*scenes[0]["agent__id"], *scenes[1]["agent__id"]]
    pt2pl = batch["map_point__to__map_polygon__edge_index"]
    assert pt2pl[:, 16:].tolist() == (scenes[1]["map_point__to__map_polygon__edge_index"]
                                      + np.array([[16], [4]])).tolist()
    pl2pl = batch["map_polygon__to__map_polygon__edge_index"]
    assert pl2pl[:, 3:].tolist() == (scenes[1]["map_polygon__to__map_polygon__edge_index"]
                                     + 4).tolist()
    assert batch["agent__num_nodes"].tolist() == [3, 5]
    assert batch["agent__av_index"].tolist() == [2, 3 + 4]
    assert batch["agent__valid_mask"].dtype == torch.bool
    assert batch["agent__position"].dtype == torch.float32


def test_collate_skips_vocabularies_and_moves(make_scene):
    scene = dict(make_scene(2, 2, 2, 12, 5), vocab_agent_type=np.array(["vehicle"]))
    batch = collate([scene])
    assert "vocab_agent_type" not in batch
    moved = to_device(batch, "cpu")
    assert moved["num_scenes"] == 1 and moved["agent__id"] == batch["agent__id"]


def test_collate_needs_scenes():
    with pytest.raises(ValueError):
        collate([])

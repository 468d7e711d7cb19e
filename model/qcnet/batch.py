"""Collate preprocessed scenes into one batch the model consumes.

A *scene* maps the flat feature names of the parity fixture (``agent__position``,
``map_point__to__map_polygon__edge_index``, ...) to numpy arrays, without the ``vocab_*``
entries. Scenes are concatenated along their node axes; edge indices are offset by the
node counts of the scenes before them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

# Edge-index keys and the node type whose offset each of their rows takes.
_EDGE_OFFSETS: dict[str, tuple[str, str]] = {
    "map_point__to__map_polygon__edge_index": ("map_point", "map_polygon"),
    "map_polygon__to__map_polygon__edge_index": ("map_polygon", "map_polygon"),
}
_NODE_TYPES = ("agent", "map_polygon", "map_point")
# Per-scene scalars: stacked into [S]; av_index becomes a batch-wide agent index.
_SCALARS = ("agent__num_nodes", "agent__av_index", "map_polygon__num_nodes",
            "map_point__num_nodes")


def _num_nodes(scene: Mapping[str, np.ndarray], node: str) -> int:
    key = f"{node}__num_nodes"
    if key in scene:
        return int(scene[key])
    return int(len(scene[f"{node}__position"]))


def collate(scenes: Sequence[Mapping[str, np.ndarray]]) -> dict[str, Any]:
    """Concatenate scenes into one batch.

    Returns tensors under the scene keys (node arrays concatenated, edge indices offset,
    scalars stacked to [S]), plus ``agent__batch``, ``map_polygon__batch`` and
    ``map_point__batch`` (scene index per node, int64), ``num_scenes`` (int) and
    ``agent__id`` as a python list of strings.
    """
    if not scenes:
        raise ValueError("collate needs at least one scene")
    counts = {node: np.array([_num_nodes(s, node) for s in scenes]) for node in _NODE_TYPES}
    offsets = {node: np.concatenate([[0], np.cumsum(c)[:-1]]) for node, c in counts.items()}
    batch: dict[str, Any] = {}
    for key in scenes[0]:
        if key.startswith("vocab_"):
            continue
        if key == "agent__id":
            batch[key] = [str(x) for s in scenes for x in s[key]]
        elif key in _SCALARS:
            values = np.array([int(s[key]) for s in scenes], dtype=np.int64)
            if key == "agent__av_index":
                values = values + offsets["agent"]
            batch[key] = torch.from_numpy(values)
        elif key in _EDGE_OFFSETS:
            src, dst = _EDGE_OFFSETS[key]
            shift = [
                np.array([[offsets[src][i]], [offsets[dst][i]]], dtype=np.int64)
                for i in range(len(scenes))
            ]
            batch[key] = torch.from_numpy(
                np.concatenate([s[key] + d for s, d in zip(scenes, shift, strict=True)], axis=1)
            )
        else:
            batch[key] = torch.from_numpy(np.concatenate([s[key] for s in scenes]))
    for node in _NODE_TYPES:
        batch[f"{node}__batch"] = torch.from_numpy(
            np.repeat(np.arange(len(scenes), dtype=np.int64), counts[node])
        )
    batch["num_scenes"] = len(scenes)
    return batch


def to_device(batch: Mapping[str, Any], device: torch.device | str) -> dict[str, Any]:
    """Move the tensors of a batch to ``device``; non-tensors are passed through."""
    return {k: v.to(device, non_blocking=True) if isinstance(v, Tensor) else v
            for k, v in batch.items()}

"""Hand-made AV1 files in the published format: sequence CSVs and a small city map.

A sequence has four tracks: OTHERS (all steps), the AGENT, the AV, and a second OTHERS that
is present at steps 10..29 only. Rows come per sweep in the order OTHERS, AGENT, AV (as in
argoverse-api's test CSV), with real-looking float timestamps 0.1 s apart, slightly jittered.
The map has four lanes of the XML layout ``vector_map_loader`` documents, and an SE(2) table.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

HEADER = ["TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y", "CITY_NAME"]
T0 = 315968367.40358
OTHER_ID = "00000000-0000-0000-0000-000000007735"
AGENT_ID = "00000000-0000-0000-0000-000000008206"
AV_ID = "00000000-0000-0000-0000-000000000000"
LATE_ID = "00000000-0000-0000-0000-000000009001"
LATE_STEPS = range(10, 30)
JITTER = {3: 0.002, 17: -0.003, 41: 0.001}  # seconds added to a few steps


def timestamp(step: int) -> float:
    return round(T0 + 0.1 * step + JITTER.get(step, 0.0), 5)


def agent_xy(step: int) -> tuple[float, float]:
    return 3000.0 + 1.5 * step, 1200.0 - 0.25 * step


def av_xy(step: int) -> tuple[float, float]:
    return 2990.0 + 1.25 * step, 1195.5


def other_xy(step: int) -> tuple[float, float]:
    return 3010.0, 1210.0 + 0.5 * step


def late_xy(step: int) -> tuple[float, float]:
    return 2950.5 - step, 1180.0


def sequence_rows(num_steps: int = 50, city: str = "PIT") -> list[dict[str, str]]:
    """The rows (column -> text) of a valid sequence of ``num_steps`` steps."""
    rows = []
    for step in range(num_steps):
        tracks = [(OTHER_ID, "OTHERS", other_xy(step)), (AGENT_ID, "AGENT", agent_xy(step)),
                  (AV_ID, "AV", av_xy(step))]
        if step in LATE_STEPS:
            tracks.append((LATE_ID, "OTHERS", late_xy(step)))
        for track_id, object_type, (x, y) in tracks:
            rows.append({"TIMESTAMP": f"{timestamp(step):.5f}", "TRACK_ID": track_id,
                         "OBJECT_TYPE": object_type, "X": repr(x), "Y": repr(y),
                         "CITY_NAME": city})
    return rows


def write_rows(path: Path, rows: list[dict[str, str]], header: list[str] = HEADER) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [",".join(header)] + [",".join(row[c] for c in header) for row in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_sequence(path: Path, num_steps: int = 50, city: str = "PIT") -> Path:
    return write_rows(path, sequence_rows(num_steps, city))


# --- the map ----------------------------------------------------------------------------------

#: node id -> (x, y): the centerline points.
NODES: dict[int, tuple[float, float]] = {
    0: (3000.0, 1200.0), 1: (3010.0, 1200.5), 2: (3020.0, 1201.0),  # lane 9604854
    3: (3035.0, 1201.5),  # lane 9604855 continues from node 2
    4: (3026.0, 1196.0), 5: (3028.0, 1188.0),  # lane 9604856 turns right from node 2
    6: (3000.0, 1196.5), 7: (3020.0, 1197.5),  # lane 9609001, right of 9604854
}


def lane_specs() -> list[dict]:
    """Each lane as the XML states it: ``tags`` (before the nodes), ``refs``, ``after`` (the
    predecessor / successor tags, after the nodes, as in argoverse-api's example way)."""
    def tags(control: str, turn: str, intersection: str, left: str, right: str) -> list:
        return [("has_traffic_control", control), ("turn_direction", turn),
                ("is_intersection", intersection), ("l_neighbor_id", left),
                ("r_neighbor_id", right)]

    return [
        {"lane_id": "9604854", "tags": tags("False", "NONE", "False", "None", "9609001"),
         "refs": [0, 1, 2],
         "after": [("predecessor", "9600001"), ("successor", "9604855"),
                   ("successor", "9604856")]},
        {"lane_id": "9604855", "tags": tags("True", "NONE", "True", "None", "None"),
         "refs": [2, 3], "after": [("predecessor", "9604854")]},
        {"lane_id": "9604856", "tags": tags("True", "RIGHT", "True", "None", "None"),
         "refs": [2, 4, 5], "after": [("predecessor", "9604854")]},
        {"lane_id": "9609001", "tags": tags("False", "NONE", "False", "9604854", "None"),
         "refs": [6, 7], "after": []},
    ]


def map_xml(nodes: dict[int, tuple[float, float]] | None = None,
            lanes: list[dict] | None = None) -> str:
    nodes = NODES if nodes is None else nodes
    lanes = lane_specs() if lanes is None else lanes
    lines = ["<?xml version='1.0' encoding='UTF-8'?>", "<ArgoverseVectorMap>"]
    lines += [f'  <node id="{i}" x="{x!r}" y="{y!r}" />' for i, (x, y) in nodes.items()]
    for lane in lanes:
        lines.append(f'  <way lane_id="{lane["lane_id"]}">')
        lines += [f'    <tag k="{k}" v="{v}" />' for k, v in lane["tags"]]
        lines += [f'    <nd ref="{ref}" />' for ref in lane["refs"]]
        lines += [f'    <tag k="{k}" v="{v}" />' for k, v in lane["after"]]
        lines.append("  </way>")
    lines.append("</ArgoverseVectorMap>")
    return "\n".join(lines) + "\n"


#: city -> raster: a quarter turn and a shift, so that a swapped axis or sign shows.
SE2 = np.array([[0.0, -1.0, 1500.0], [1.0, 0.0, -2800.0], [0.0, 0.0, 1.0]])
PREFIX = {"PIT": "PIT_10314", "MIA": "MIA_10316"}


def xml_path(map_dir: Path, city: str = "PIT") -> Path:
    return map_dir / f"pruned_argoverse_{PREFIX[city]}_vector_map.xml"


def se2_path(map_dir: Path, city: str = "PIT") -> Path:
    return map_dir / f"{PREFIX[city]}_npyimage_to_city_se2_2019_05_28.npy"


def write_city_map(map_dir: Path, city: str = "PIT", xml: str | None = None,
                   se2: np.ndarray = SE2) -> Path:
    """Write ``city``'s vector map (``xml``, default ``map_xml()``) and SE(2) table."""
    map_dir.mkdir(parents=True, exist_ok=True)
    xml_path(map_dir, city).write_text(map_xml() if xml is None else xml)
    np.save(se2_path(map_dir, city), se2)
    return map_dir


# --- an mmTransformer world -------------------------------------------------------------------


def small_mmtrans_config():
    """A small mmTransformer of AV1's 20 observed and 30 predicted steps: fast on CPU."""
    from model.mmtrans.config import MMTransConfig

    return MMTransConfig(subgraph_width=8, hidden_dim=32, ff_dim=64, position_dim=16,
                         summary_dim=32, head_dim=32)


def mmtrans_world(root: Path, train: int = 2, val: int = 3, seed: int = 0):
    """Hand-made AV1 sequences in train and val, their shards and a random mmTransformer
    base; -> (shards, base checkpoint, the base in eval mode)."""
    import torch

    from model.mmtrans.checkpoint import save_mmtrans
    from model.mmtrans.mmtransformer import MMTransformer
    from pipeline.cli import main

    for seq_id in range(1, train + 1):
        write_sequence(root / "world" / "train" / "data" / f"{seq_id}.csv")
    for seq_id in range(11, 11 + val):
        write_sequence(root / "world" / "val" / "data" / f"{seq_id}.csv")
    write_city_map(root / "world" / "map_files")
    shards = root / "shards"
    assert main(["shards", "--format", "av1", "--root", str(root / "world"), "--out",
                 str(shards), "--workers", "1"]) == 0
    torch.manual_seed(seed)
    model = MMTransformer(small_mmtrans_config()).eval()
    ckpt = save_mmtrans(model, torch.randn(6, 2) * 10, root / "base.ckpt")
    return shards, ckpt, model

"""AV2 map archives (``log_map_archive_<id>.json``) cropped around the AV.

The layout mirrors the real files: top-level ``drivable_areas``, ``lane_segments`` and
``pedestrian_crossings`` keyed by the element id as a string, each element carrying its integer
``id``; points as ``{"x", "y", "z"}`` rounded to centimetres; keys sorted. Lane segments store
their boundaries and a centreline resampled every 2 m or less (av2's loader ignores the stored
centreline and derives one from the boundaries, but the dataset's files carry it, with z = 0).
"""

from __future__ import annotations

import json

import numpy as np

from pipeline.synth.geometry import polyline_lengths, resample_count
from pipeline.synth.roads import RoadNetwork

#: Largest distance between stored centreline points (m), as in AV2's maps.
CENTERLINE_SPACING = 2.0


def _points(xy: np.ndarray, z: np.ndarray) -> list[dict[str, float]]:
    # + 0.0 turns the -0.0 of rounding into 0.0.
    rounded = (np.round(np.column_stack([xy, z]), 2) + 0.0).tolist()
    return [{"x": x, "y": y, "z": h} for x, y, h in rounded]


def _near(points: np.ndarray, anchors: np.ndarray, radius: float) -> bool:
    """Whether any of ``points`` ``(K, 2)`` lies within ``radius`` of any ``anchors`` ``(A, 2)``."""
    d2 = ((points[:, None, :] - anchors[None, :, :]) ** 2).sum(-1)
    return bool(d2.min() < radius * radius)


def map_archive(net: RoadNetwork, anchors: np.ndarray, radius: float) -> str:
    """The JSON text of ``net`` cropped to ``radius`` around ``anchors`` ``(A, 2)`` (the AV's
    path). References to cropped-away lanes are kept, as in AV2's cropped maps."""
    lanes = {}
    for lane in net.lanes.values():
        if not _near(lane.center[::4], anchors, radius):
            continue
        length = polyline_lengths(lane.center)[-1]
        center = resample_count(lane.center, max(2, int(np.ceil(length / CENTERLINE_SPACING)) + 1))
        lanes[str(lane.id)] = {
            "centerline": _points(center, np.zeros(len(center))),
            "id": lane.id,
            "is_intersection": lane.is_intersection,
            "lane_type": lane.lane_type,
            "left_lane_boundary": _points(lane.left_boundary, net.z(lane.left_boundary)),
            "left_lane_mark_type": lane.left_mark,
            "left_neighbor_id": lane.left_neighbor,
            "predecessors": lane.predecessors,
            "right_lane_boundary": _points(lane.right_boundary, net.z(lane.right_boundary)),
            "right_lane_mark_type": lane.right_mark,
            "right_neighbor_id": lane.right_neighbor,
            "successors": lane.successors,
        }
    areas = {str(i): {"area_boundary": _points(ring, net.z(ring)), "id": i}
             for i, ring in net.drivable if _near(ring, anchors, radius)}
    crossings = {str(i): {"edge1": _points(e1, net.z(e1)), "edge2": _points(e2, net.z(e2)),
                          "id": i}
                 for i, e1, e2 in net.crosswalks
                 if _near(np.concatenate([e1, e2]), anchors, radius)}
    return json.dumps({"drivable_areas": areas, "lane_segments": lanes,
                       "pedestrian_crossings": crossings}, sort_keys=True)

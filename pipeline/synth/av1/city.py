"""Each AV1 city's one road network, and its map files in AV1's format.

AV1 has one map per city for all its sequences, while the AV2 generator builds one small road
layout per scenario (a 4-way or 3-way junction, or a plain road: ``pipeline.synth.roads``). A
synthetic AV1 city is therefore a grid of such layouts, *tiles*, built once per city from the
world seed at fixed, well separated centres: a sequence simulates its traffic on one tile (the
traffic model needs a layout's arms, not only its lanes) and its coordinates are the city's.
Tiles are not joined to one another: a lane that leaves a tile ends without successors, as at
the edge of a pruned AV1 map.

The map keeps the lanes AV1's maps have, the vehicle and bus lanes (AV1 maps no bike lanes);
ids are renumbered per city so that they are unique across its tiles.
"""

from __future__ import annotations

import io
import json
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from pipeline.av1 import schema
from pipeline.synth.geometry import resample_count
from pipeline.synth.roads import RoadNetwork, build_intersection, build_road

#: The cities, in the order of the seed streams (``schema.CITIES``: PIT, MIA).
CITY_NAMES: tuple[str, ...] = tuple(schema.CITIES)
#: Tiles per city, in a GRID_COLUMNS x GRID_ROWS grid.
GRID_COLUMNS, GRID_ROWS = 4, 4
#: Distance between tile centres (m): a junction's arms reach about 230 m from its centre, a
#: plain road 200 m, so neighbouring tiles never overlap.
TILE_SPACING = 600.0
#: The layouts of one city's tiles: AV2's mix of 4-way (45 %), 3-way (35 %) and plain roads
#: (20 %), each kind at least three times; their places in the grid are drawn from the seed.
TILE_KINDS: tuple[str, ...] = ("cross",) * 7 + ("tee",) * 6 + ("road",) * 3
assert len(TILE_KINDS) == GRID_COLUMNS * GRID_ROWS
#: Centre of the first tile in each city's frame (m): AV1 city coordinates are positive and a
#: few kilometres large.
GRID_ORIGIN: dict[str, tuple[float, float]] = {"PIT": (1800.0, 600.0), "MIA": (600.0, 1500.0)}
#: First lane id of each city (AV1's lane ids are seven-digit integers).
LANE_ID_BASE: dict[str, int] = {"PIT": 9_600_000, "MIA": 2_400_000}
#: Lane types of the AV2 generator that AV1's vector maps have.
AV1_LANE_TYPES = ("VEHICLE", "BUS")
#: Points per centreline in the XML: AV1's lane segments mostly carry ten.
CENTERLINE_POINTS = 10
#: Raster border around the lanes (m): the SE(2) table maps the city's lower-left corner, less
#: this, to pixel (0, 0).
RASTER_MARGIN = 50.0
#: Tag of the city streams in the world's SeedSequence, apart from the sequences' streams.
CITY_STREAM = 1
_TURNS = {"left": "LEFT", "right": "RIGHT", "straight": "NONE"}
_XML_ROOT = "ArgoverseVectorMap"


def _city_index(city: str) -> int:
    if city not in CITY_NAMES:
        raise ValueError(f"unknown AV1 city {city!r} (AV1 has {', '.join(CITY_NAMES)})")
    return CITY_NAMES.index(city)


def num_tiles() -> int:
    return GRID_COLUMNS * GRID_ROWS


def tile_kinds(seed: int, city: str) -> tuple[str, ...]:
    """The layout kind of each tile (row-major in the grid), shuffled from the seed."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, CITY_STREAM, _city_index(city)]))
    return tuple(TILE_KINDS[i] for i in rng.permutation(len(TILE_KINDS)))


def tile_center(city: str, tile: int) -> np.ndarray:
    """[2] the centre of ``tile`` (row-major index) in the city frame."""
    row, column = divmod(tile, GRID_COLUMNS)
    x0, y0 = GRID_ORIGIN[city]
    return np.array([x0 + column * TILE_SPACING, y0 + row * TILE_SPACING])


@lru_cache(maxsize=2 * GRID_COLUMNS * GRID_ROWS)
def tile_network(seed: int, city: str, tile: int) -> RoadNetwork:
    """The road layout of ``tile``, a pure function of (seed, city, tile).

    Cached: every sequence on the tile simulates on this one object, which the traffic
    simulation only reads.
    """
    kind = tile_kinds(seed, city)[tile]
    rng = np.random.default_rng(np.random.SeedSequence(
        [seed, CITY_STREAM, _city_index(city), 1, tile]))
    center = tile_center(city, tile)
    if kind == "road":
        return build_road(rng, center)
    return build_intersection(rng, center, 4 if kind == "cross" else 3)


@dataclass(frozen=True)
class CityLane:
    """One lane segment of a city map, with the AV1 attributes of its ``<way>``."""

    lane_id: int
    centerline: np.ndarray  # [CENTERLINE_POINTS, 2] city x, y in travel order
    width: float
    predecessors: tuple[int, ...]
    successors: tuple[int, ...]
    left_neighbor: int | None
    right_neighbor: int | None
    turn_direction: str  # one of schema.TURN_DIRECTIONS
    is_intersection: bool
    has_traffic_control: bool


def _renumber(related: list[int], ids: dict[int, int]) -> tuple[int, ...]:
    """The city ids of the ``related`` lanes; bike lanes are not in the map, nor references
    to them."""
    return tuple(ids[n] for n in related if n in ids)


def city_lanes(seed: int, city: str) -> list[CityLane]:
    """Every AV1 lane of the city: tile by tile, each tile's lanes in the generator's order."""
    lanes: list[CityLane] = []
    next_id = LANE_ID_BASE[city]
    for tile in range(num_tiles()):
        net = tile_network(seed, city, tile)
        kept = [lane for lane in net.lanes.values() if lane.lane_type in AV1_LANE_TYPES]
        ids = {lane.id: next_id + i for i, lane in enumerate(kept)}
        next_id += len(kept)
        turns = {c.lane_id: _TURNS[c.turn] for c in net.connectors}
        for lane in kept:
            lanes.append(CityLane(
                lane_id=ids[lane.id],
                centerline=resample_count(lane.center, CENTERLINE_POINTS),
                width=lane.width,
                predecessors=_renumber(lane.predecessors, ids),
                successors=_renumber(lane.successors, ids),
                left_neighbor=ids.get(lane.left_neighbor),
                right_neighbor=ids.get(lane.right_neighbor),
                turn_direction=turns.get(lane.id, "NONE"),
                is_intersection=lane.is_intersection,
                # Every junction of the generator is signalised; its connectors are the lanes
                # under the signal's control.
                has_traffic_control=lane.is_intersection))
    return lanes


def _number(value: float) -> str:
    # Millimetres; + 0.0 turns the -0.0 of rounding into 0.0.
    return repr(round(float(value), 3) + 0.0)


def _boolean(value: bool) -> str:
    return "True" if value else "False"


def _neighbor(lane_id: int | None) -> str:
    return schema.NO_NEIGHBOR if lane_id is None else str(lane_id)


def vector_map_xml(lanes: list[CityLane]) -> bytes:
    """The ``pruned_argoverse_<CITY>_<ID>_vector_map.xml`` of ``lanes``: every ``<node>``
    first, then one ``<way>`` per lane with its tags, node refs, then predecessor and
    successor tags (argoverse-api's example way); one node list per lane."""
    tags = schema.XML
    root = ET.Element(_XML_ROOT)
    refs: list[list[int]] = []
    node_id = 0
    for lane in lanes:
        refs.append(list(range(node_id, node_id + len(lane.centerline))))
        for x, y in lane.centerline:
            ET.SubElement(root, tags.node, {tags.node_id: str(node_id), tags.node_x: _number(x),
                                            tags.node_y: _number(y)})
            node_id += 1
    for lane, lane_refs in zip(lanes, refs, strict=True):
        way = ET.SubElement(root, tags.way, {tags.way_lane_id: str(lane.lane_id)})
        unique = {schema.HAS_TRAFFIC_CONTROL: _boolean(lane.has_traffic_control),
                  schema.TURN_DIRECTION: lane.turn_direction,
                  schema.IS_INTERSECTION: _boolean(lane.is_intersection),
                  schema.L_NEIGHBOR_ID: _neighbor(lane.left_neighbor),
                  schema.R_NEIGHBOR_ID: _neighbor(lane.right_neighbor)}
        for key in schema.LANE_TAGS:
            ET.SubElement(way, tags.tag, {tags.tag_key: key, tags.tag_value: unique[key]})
        for ref in lane_refs:
            ET.SubElement(way, tags.nd, {tags.nd_ref: str(ref)})
        for key, related in ((schema.PREDECESSOR, lane.predecessors),
                             (schema.SUCCESSOR, lane.successors)):
            for other in related:
                ET.SubElement(way, tags.tag, {tags.tag_key: key, tags.tag_value: str(other)})
    ET.indent(root)
    out = io.BytesIO()
    ET.ElementTree(root).write(out, encoding="UTF-8", xml_declaration=True)
    return out.getvalue() + b"\n"


def npyimage_to_city_se2(lanes: list[CityLane]) -> np.ndarray:
    """[3, 3] the SE(2) table: city (x, y) -> raster (column, row) at 1 m per pixel, a pure
    shift that puts the lanes' lower-left corner, less ``RASTER_MARGIN``, at pixel (0, 0)."""
    low = np.min([lane.centerline.min(axis=0) for lane in lanes], axis=0)
    matrix = np.eye(3)
    matrix[:2, 2] = -(np.floor(low) - RASTER_MARGIN)
    return matrix


def halluc_bbox_table(lanes: list[CityLane]) -> np.ndarray:
    """[L, 4] ``x_min, y_min, x_max, y_max`` of each lane's polygon (its centreline widened by
    half its width), in ``lanes`` order: argoverse-api's Manhattan lane-search table."""
    boxes = [np.concatenate([lane.centerline.min(axis=0) - lane.width / 2,
                             lane.centerline.max(axis=0) + lane.width / 2]) for lane in lanes]
    return np.array(boxes, dtype=np.float64).reshape(-1, 4)


def _npy(array: np.ndarray) -> bytes:
    out = io.BytesIO()
    np.save(out, array, allow_pickle=False)
    return out.getvalue()


def map_file_contents(seed: int, city: str) -> dict[str, bytes]:
    """File name in ``map_files/`` -> bytes, for the city's files this generator writes: the
    vector map, the SE(2) table and the lane-search table with its index (no rasters)."""
    lanes = city_lanes(seed, city)
    names = schema.city_map_files(schema.CITIES[city])
    index = {str(i): lane.lane_id for i, lane in enumerate(lanes)}
    return {
        names.vector_map: vector_map_xml(lanes),
        names.npyimage_to_city_se2: _npy(npyimage_to_city_se2(lanes)),
        names.halluc_bbox_table: _npy(halluc_bbox_table(lanes)),
        names.tableidx_to_laneid: (json.dumps(index) + "\n").encode(),
    }


def map_file_names(city: str) -> tuple[str, ...]:
    """The names ``map_file_contents`` returns, without building the city."""
    names = schema.city_map_files(schema.CITIES[city])
    return (names.vector_map, names.npyimage_to_city_se2, names.halluc_bbox_table,
            names.tableidx_to_laneid)

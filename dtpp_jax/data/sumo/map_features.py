"""A SUMO network as ScenarioNet `map_features` (lanes with connectivity, crosswalks, road edges).

Feature ids are consecutive integers stored as str keys (as in native Waymo files), and
`entry_lanes` / `exit_lanes` hold int ids. Lanes are every vehicle lane of the network
including the junction-internal lanes (SUMO's connection paths through intersections), so
the lane graph is connected through junctions; long lanes are split into pieces of at most
MAX_LANE_PIECE_M, chained by the same graph. Geometry is the network frame, metres, z = 0.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from dtpp_jax.data.sumo.geometry import densify, offset, with_zeros

POINT_SPACING_M = 0.5  # polyline resolution, like native Waymo maps
MAX_LANE_PIECE_M = 50.0  # lanes are exported in pieces at most this long (nuPlan-sized lanes)
MPS_TO_KMH, MPS_TO_MPH = 3.6, 2.2369362920544


@dataclasses.dataclass(frozen=True)
class MapExport:
    """map_features (feature id str -> dict) and sumo lane id -> feature ids (int) of its
    pieces in driving order (`lane_ids`: the first piece, where a lane begins)."""

    features: dict
    lane_ids: dict
    lane_pieces: dict


def is_vehicle_lane(lane) -> bool:
    """A lane cars or bicycles may use (sidewalks, crossings and walking areas are not)."""
    return lane.allows("passenger") or lane.allows("bicycle")


def export_map(net) -> MapExport:
    """Convert a sumolib Net read with withInternal=True to ScenarioNet map features.

    Every vehicle lane becomes ceil(length / MAX_LANE_PIECE_M) lane features of equal length
    (consecutive pieces share an end point and are each other's exit / entry lane); the last
    piece leads to the first piece of every SUMO successor. Junction-internal pieces
    (`interpolating`) carry as speed limit the largest limit of the road lanes they join
    (nuPlan's lane-connector rule); `sumo_speed_limit_kmh` keeps SUMO's own (turn-speed
    limited) value.
    """
    lanes = [lane for edge in net.getEdges(withInternal=True)
             if edge.getFunction() in ("", "internal") for lane in edge.getLanes()
             if is_vehicle_lane(lane)]
    index_of = {lane.getID(): index for index, lane in enumerate(lanes)}
    exits, entries = _lane_graph(lanes, index_of)
    pieces = [split_polyline(densify(lane.getShape(), POINT_SPACING_M), MAX_LANE_PIECE_M)
              for lane in lanes]
    first_ids = np.cumsum([0] + [len(p) for p in pieces])
    piece_ids = [list(range(first_ids[i], first_ids[i + 1])) for i in range(len(lanes))]
    features: dict = {}
    for index, lane in enumerate(lanes):
        internal = lane.getEdge().getFunction() == "internal"
        limit = _connector_limit(index, lanes, exits, entries) if internal else lane.getSpeed()
        ids = piece_ids[index]
        for order, (feature_id, polyline) in enumerate(zip(ids, pieces[index])):
            last = order == len(ids) - 1
            features[str(feature_id)] = {
                "type": "LANE_BIKE_LANE" if not lane.allows("passenger") else
                        "LANE_SURFACE_STREET",
                "polyline": with_zeros(polyline),
                "entry_lanes": ([piece_ids[j][-1] for j in sorted(entries[index])]
                                if order == 0 else [ids[order - 1]]),
                "exit_lanes": ([piece_ids[j][0] for j in sorted(exits[index])] if last
                               else [ids[order + 1]]),
                "speed_limit_kmh": round(float(limit) * MPS_TO_KMH, 3),
                "speed_limit_mph": round(float(limit) * MPS_TO_MPH, 3),
                "sumo_speed_limit_kmh": round(float(lane.getSpeed()) * MPS_TO_KMH, 3),
                "lane_width_m": round(float(lane.getWidth()), 3),
                "interpolating": internal,
                "sumo_id": lane.getID(),
                "sumo_piece": order,
            }
    extras = _crosswalks(net) + _road_lines_and_edges(net, lanes)
    for offset_index, feature in enumerate(extras):
        features[str(int(first_ids[-1]) + offset_index)] = feature
    lane_pieces = {lane.getID(): piece_ids[i] for i, lane in enumerate(lanes)}
    return MapExport(features=features,
                     lane_ids={lane_id: ids[0] for lane_id, ids in lane_pieces.items()},
                     lane_pieces=lane_pieces)


def split_polyline(points: np.ndarray, max_length: float) -> list[np.ndarray]:
    """Cut a polyline (N, 2) m into ceil(length / max_length) pieces of equal arc length;
    each piece (N_i >= 2, 2) starts where the previous one ends."""
    points = np.asarray(points, np.float64)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=-1))])
    count = max(1, int(np.ceil(arc[-1] / max_length - 1e-9)))
    cuts = arc[-1] * np.arange(count + 1) / count
    pieces = []
    for start, end in zip(cuts[:-1], cuts[1:]):
        ends = np.stack([np.interp([start, end], arc, points[:, 0]),
                         np.interp([start, end], arc, points[:, 1])], axis=-1)
        inside = points[(arc > start + 1e-6) & (arc < end - 1e-6)]
        pieces.append(np.concatenate([ends[:1], inside, ends[1:]], axis=0))
    return pieces


def _connector_limit(index: int, lanes: list, exits: list, entries: list) -> float:
    """m/s: the largest speed limit of the road lanes a junction-internal lane joins (through
    chains of internal lanes)."""
    limits, seen, stack = [], {index}, [index]
    while stack:
        current = stack.pop()
        for neighbour in exits[current] | entries[current]:
            if neighbour in seen:
                continue
            seen.add(neighbour)
            if lanes[neighbour].getEdge().getFunction() == "internal":
                stack.append(neighbour)
            else:
                limits.append(lanes[neighbour].getSpeed())
    return max(limits) if limits else lanes[index].getSpeed()


def _lane_graph(lanes: list, lane_ids: dict) -> tuple[list[set], list[set]]:
    """Successor / predecessor sets (int ids) from SUMO connections, through internal lanes."""
    exits = [set() for _ in lanes]
    has_own_connections = {lane.getID() for lane in lanes if lane.getOutgoing()}
    for lane in lanes:
        for connection in lane.getOutgoing():
            target, via = connection.getToLane().getID(), connection.getViaLaneID()
            first = via if via else target
            if first in lane_ids and target in lane_ids:
                exits[lane_ids[lane.getID()]].add(lane_ids[first])
                # sumolib lists no connection from some internal lanes: it leads to the target.
                if via and via not in has_own_connections:
                    exits[lane_ids[via]].add(lane_ids[target])
    entries = [set() for _ in lanes]
    for source, targets in enumerate(exits):
        for target in targets:
            entries[target].add(source)
    return exits, entries


def _crosswalks(net) -> list[dict]:
    """One CROSSWALK polygon (4, 3) per pedestrian crossing: its centre line widened."""
    features = []
    for edge in net.getEdges(withInternal=True):
        if edge.getFunction() != "crossing":
            continue
        lane = edge.getLanes()[0]
        centre = np.asarray(lane.getShape(), np.float64)[[0, -1]]
        half = lane.getWidth() / 2.0
        left, right = offset(centre, half), offset(centre, -half)
        polygon = np.stack([right[0], right[1], left[1], left[0]], axis=0)
        features.append({"type": "CROSSWALK", "polygon": with_zeros(polygon),
                         "sumo_id": edge.getID()})
    return features


def _road_lines_and_edges(net, lanes: list) -> list[dict]:
    """Kerbs (ROAD_EDGE_BOUNDARY), lane dividers and centre lines between opposite directions.

    Along each edge: the right side of its rightmost vehicle lane is a kerb; the left side of
    its leftmost lane is a centre line when an opposite edge exists, else a kerb; lanes are
    separated by broken white lines. In junctions, right turns from the rightmost lane into the
    rightmost lane trace the kerb of the corner, and where a junction only joins or splits one
    road (merges, lane drops) the outer paths through it continue the kerbs.
    """
    features = []
    outer_lanes = {}  # edge id -> its vehicle lanes, rightmost first
    for edge in net.getEdges(withInternal=False):
        vehicle = sorted((l for l in edge.getLanes() if is_vehicle_lane(l)),
                         key=lambda l: l.getIndex())
        if vehicle:
            outer_lanes[edge.getID()] = vehicle
    left_sides = {edge_id: offset(np.asarray(vehicle[-1].getShape(), np.float64),
                                  vehicle[-1].getWidth() / 2.0)
                  for edge_id, vehicle in outer_lanes.items()}
    for edge_id, vehicle in outer_lanes.items():
        features.append(_line("ROAD_EDGE_BOUNDARY", vehicle[0], -1.0, edge_id))
        for lower in vehicle[:-1]:
            features.append(_line("ROAD_LINE_BROKEN_SINGLE_WHITE", lower, 1.0, edge_id))
        opposite = _opposite_edges(edge_id, left_sides)
        if not opposite:
            features.append(_line("ROAD_EDGE_BOUNDARY", vehicle[-1], 1.0, edge_id))
        elif edge_id < min(opposite):  # one centre line per pair of directions
            features.append(_line("ROAD_LINE_SOLID_DOUBLE_YELLOW", vehicle[-1], 1.0, edge_id))
    lane_by_id = {lane.getID(): lane for lane in lanes}
    for lane in lanes:
        for connection in lane.getOutgoing():
            via = lane_by_id.get(connection.getViaLaneID())
            if via is not None and lane.getEdge().getFunction() == "" and _is_kerb_path(
                    connection):
                side = -1.0 if _outermost(connection.getFromLane(), right=True) else 1.0
                features.append(_line("ROAD_EDGE_BOUNDARY", via, side, via.getID()))
    return features


def _opposite_edges(edge_id: str, left_sides: dict, tolerance_m: float = 3.6) -> list[str]:
    """Edges running the other way beside this edge's left side (within a turn-bay width)."""
    own = densify(left_sides[edge_id], 1.0)
    middle = own[len(own) // 2]
    direction = own[-1] - own[0]
    opposite = []
    for other, side in left_sides.items():
        other_direction = side[-1] - side[0]
        antiparallel = np.dot(direction, other_direction) < -0.9 * np.linalg.norm(
            direction) * np.linalg.norm(other_direction)
        if other != edge_id and antiparallel and _distance_to_polyline(middle, side) < tolerance_m:
            opposite.append(other)
    return sorted(opposite)


def _distance_to_polyline(point: np.ndarray, polyline: np.ndarray) -> float:
    """Euclidean distance (m) from a point (2,) to a polyline (N, 2)."""
    starts, ends = polyline[:-1], polyline[1:]
    direction = ends - starts
    fraction = np.clip(np.sum((point - starts) * direction, -1)
                       / np.maximum(np.sum(direction * direction, -1), 1e-12), 0.0, 1.0)
    closest = starts + fraction[:, None] * direction
    return float(np.min(np.linalg.norm(point - closest, axis=-1)))


def _outermost(lane, *, right: bool) -> bool:
    vehicle = [l.getIndex() for l in lane.getEdge().getLanes() if is_vehicle_lane(l)]
    return lane.getIndex() == (min(vehicle) if right else max(vehicle))


def _is_kerb_path(connection) -> bool:
    """Whether the path of `connection` runs along the outline of the junction's road area."""
    source, target = connection.getFromLane(), connection.getToLane()
    right_side = _outermost(source, right=True) and _outermost(target, right=True)
    if right_side and connection.getDirection() in ("r", "R"):
        return True
    node = source.getEdge().getToNode()
    roads_in = [e for e in node.getIncoming() if any(is_vehicle_lane(l) for l in e.getLanes())]
    roads_out = [e for e in node.getOutgoing() if any(is_vehicle_lane(l) for l in e.getLanes())]
    simple = (len(roads_in) == 1 or len(roads_out) == 1) and len(roads_in) + len(roads_out) <= 3
    if not simple or connection.getDirection() not in ("s", "r", "l", "R", "L"):
        return False
    two_way = any(o.getToNode() == source.getEdge().getFromNode() for o in roads_out)
    left_side = (not two_way and _outermost(source, right=False)
                 and _outermost(target, right=False))
    return right_side or left_side


def _line(kind: str, lane, side: float, source_id: str) -> dict:
    """Polyline `side` * half a lane width from `lane`'s centre (side +1 left, -1 right)."""
    points = offset(np.asarray(lane.getShape(), np.float64), side * lane.getWidth() / 2.0)
    return {"type": kind, "polyline": with_zeros(densify(points, POINT_SPACING_M)),
            "sumo_id": source_id}

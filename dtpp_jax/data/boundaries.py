"""Lane geometry from lane boundaries (host side, numpy): centre lines, per-point widths and
the outer road edges of a set of lanes.

Used by the readers of maps that give each lane its left and right boundary (CommonRoad
lanelets, Argoverse 2 lane segments). All coordinates are metres in one planar map frame.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

EDGE_PROBE_M = 0.3  # a boundary point is on the road edge when this far outside it is off-road


def resample_polyline(xy: np.ndarray, count: int) -> np.ndarray:
    """(N >= 1, 2) polyline -> (count, 2) points evenly spaced by arc length, ends kept.
    A polyline of zero length repeats its first point."""
    xy = np.asarray(xy, np.float64)
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    if along[-1] <= 0.0:
        return np.repeat(xy[:1], count, axis=0)
    targets = np.linspace(0.0, along[-1], count)
    return np.stack([np.interp(targets, along, xy[:, 0]), np.interp(targets, along, xy[:, 1])],
                    axis=-1)


def centreline_and_widths(left: np.ndarray, right: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Centre line and per-point widths of a lane from its boundaries.

    Args:
      left, right: (N, 2) and (M, 2) boundary polylines in the driving direction, m.
    Returns:
      centre: (K, 2) midpoints of paired boundary points, K = max(N, M); boundaries of
        unequal point counts are first resampled by arc length to K points each.
      width: (K, 2) distance (m) from each centre point to the paired left and right
        boundary point (the ScenarioNet / Waymo `width` columns).
    """
    left, right = np.asarray(left, np.float64)[:, :2], np.asarray(right, np.float64)[:, :2]
    if len(left) != len(right):
        count = max(len(left), len(right))
        left, right = resample_polyline(left, count), resample_polyline(right, count)
    centre = 0.5 * (left + right)
    width = np.stack([np.linalg.norm(left - centre, axis=1),
                      np.linalg.norm(right - centre, axis=1)], axis=1)
    return centre, width


def lane_polygon(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """(N + M, 2) outline of the lane area: the left boundary, then the right one reversed."""
    return np.concatenate([np.asarray(left)[:, :2], np.asarray(right)[::-1, :2]])


def points_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(P,) bool, even-odd rule: which of points (P, 2) lie inside polygon (V >= 3, 2)."""
    a, b = polygon, np.roll(polygon, -1, axis=0)  # edges a -> b
    x, y = points[:, :1], points[:, 1:2]  # (P, 1)
    straddles = (a[None, :, 1] > y) != (b[None, :, 1] > y)  # (P, V)
    dy = np.where(straddles, b[None, :, 1] - a[None, :, 1], 1.0)
    cross_x = a[None, :, 0] + (y - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / dy
    return (np.sum(straddles & (x < cross_x), axis=1) % 2) == 1


def outer_edges(lanes: Sequence[tuple[np.ndarray, np.ndarray]], *,
                probe: float = EDGE_PROBE_M) -> list[np.ndarray]:
    """Road-edge polylines of the union of lane areas, taken from the lanes' own boundaries.

    A boundary point is an edge point when the point `probe` m beyond it (along the
    boundary's outward normal: left of the left boundary, right of the right one) lies in no
    lane area; each run of >= 2 consecutive edge points of one boundary is one polyline.
    Shared boundaries between neighbouring lanes and boundaries covered by overlapping lanes
    (intersections) are therefore not edges, whatever the map's adjacency records say.

    Args: lanes: L pairs (left (N, 2), right (M, 2)) in the driving direction, m.
    Returns: list of (K >= 2, 2) float64 polylines, m.
    """
    polygons = [lane_polygon(left, right) for left, right in lanes]
    boxes = np.array([[*p.min(axis=0), *p.max(axis=0)] for p in polygons]) if polygons else \
        np.zeros((0, 4))
    edges = []
    for left, right in lanes:
        for bound, side in ((np.asarray(left)[:, :2], 1.0), (np.asarray(right)[:, :2], -1.0)):
            if len(bound) < 2:
                continue
            probes = bound + side * probe * _left_normals(bound)
            covered = np.zeros(len(bound), bool)
            near = np.flatnonzero(np.all(boxes[:, :2] <= probes.max(axis=0), axis=1)
                                  & np.all(boxes[:, 2:] >= probes.min(axis=0), axis=1))
            for k in near:
                covered |= points_in_polygon(probes, polygons[k])
            edges += _runs(bound, ~covered)
    return edges


def _left_normals(line: np.ndarray) -> np.ndarray:
    """(N, 2) unit normals pointing left of a polyline (N >= 2, 2), averaged at inner points."""
    seg = np.diff(line, axis=0)
    seg = seg / np.maximum(np.linalg.norm(seg, axis=1, keepdims=True), 1e-9)
    tangent = np.concatenate([seg[:1], seg[:-1] + seg[1:], seg[-1:]])
    tangent = tangent / np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    return np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)


def _runs(points: np.ndarray, mask: np.ndarray) -> list[np.ndarray]:
    """The runs of >= 2 consecutive points (N, 2) where mask (N,) holds."""
    out, start = [], None
    for i, flag in enumerate(list(mask) + [False]):
        if flag and start is None:
            start = i
        elif not flag and start is not None:
            if i - start >= 2:
                out.append(points[start:i].copy())
            start = None
    return out


def distance_to_polyline(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """(P,) distance (m) from each of points (P, 2) to the polyline line (N >= 1, 2)."""
    points, line = np.asarray(points, np.float64)[:, :2], np.asarray(line, np.float64)[:, :2]
    if len(line) == 1:
        return np.linalg.norm(points - line[0], axis=1)
    a, b = line[:-1], line[1:]  # (S, 2)
    ab = b - a
    t = np.einsum("psk,sk->ps", points[:, None] - a[None], ab) / np.maximum(
        np.sum(ab * ab, axis=1), 1e-12)
    closest = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    return np.min(np.linalg.norm(points[:, None] - closest, axis=-1), axis=1)

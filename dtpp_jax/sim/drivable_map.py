"""Drivable geometry of a ScenarioNet map for the closed-loop metrics (host side, numpy).

Two things, both in the map frame (metres):

1. Lane half widths per centreline point (`lane_half_widths`), from the source where it has
   them, with a mask of where it does:
   - native Waymo `width` (N, 2): the distances (m) from each centreline point to the lane's
     left and right boundary (checked on the shared scenes: column 0 matches the distance to
     the `left_boundaries` features to 0.02 m, column 1 the right ones); 0 where the lane has
     no boundary there (intersections). Half width = mean of the positive columns.
   - nuScenes lane `polygon` (M, 2): the lane area; half width = mean of the distances along
     the centreline normal (left, right) to the polygon outline, where a normal meets it
     within LANE_RAY_CAP_M.
   - our SUMO exporter's `lane_width_m` (scalar): half of it at every point.
   Elsewhere (converted Waymo lanes, Waymo intersection points, nuScenes lane connectors)
   the width is unknown and the caller's default applies (DEFAULT_HALF_WIDTH_M, 1.75 m).
   Known half widths are clipped to [MIN_HALF_WIDTH_M, MAX_HALF_WIDTH_M] (0.5, 3.5 m).

2. Road corridors (`corridor_quads`): the drivable area near the ego's log as quadrilaterals.
   Every drivable lane is sampled every `spacing` m; at each sample a ray along the left and
   the right normal runs to the first road edge it crosses, capped at `cap` m (no edge within
   the cap, e.g. across an intersection: the cap). Consecutive samples give one quad
   [left_i, left_i+1, right_i+1, right_i]; the drivable area is the union of the quads (and
   of the lane strips). Road edges are ROAD_EDGE_TYPES polylines (Waymo, SUMO kerbs) and the
   nuScenes drivable-area outlines (`boundary_<k>` features: exterior rings and city-block
   holes alike are edges). A map without any road edge gets no corridors (lane strips only):
   the cap is for open sides, not for maps without edge data. Between two samples a quad is
   straight, so it may cut a road-edge corner by a fraction of the spacing.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from dtpp_jax.data.scenario_arrays import dedupe_mask

DEFAULT_HALF_WIDTH_M = 1.75
MIN_HALF_WIDTH_M = 0.5  # known half widths are clipped to [MIN, MAX]: below is a glitch,
MAX_HALF_WIDTH_M = 3.5  # above is a merge / bay opening, not the lane (a 7 m lane at most)
LANE_RAY_CAP_M = 5.0  # nuScenes: a lane polygon side farther than this is not the lane's
ROAD_EDGE_TYPES = ("ROAD_EDGE_BOUNDARY", "ROAD_EDGE_MEDIAN", "UNKNOWN")
OUTLINE_PREFIX = "boundary_"  # nuScenes drivable-area outline features
_RAY_CHUNK = 512  # rays per vectorised block (keeps the (rays, segments) arrays small)


# ------------------------------------------------------------------------------ lane widths


def lane_half_widths(feature: Mapping, polyline: np.ndarray, *, where: str = "lane"
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Half widths (N,) m and whether each is known (N,) bool, for the points of a lane.

    Args:
      feature: the lane's map feature (normalised: `polyline` (N_raw, 2) float64).
      polyline: (N, 2) the lane's centreline with consecutive duplicates dropped (as
        dtpp_jax.data.scenario_arrays.dedupe makes it from feature['polyline']).
      where: names the feature in errors.
    Returns (half, known); unknown points hold DEFAULT_HALF_WIDTH_M.
    Raises ValueError naming `where` and the key for a malformed `width`, `lane_width_m` or
      `polygon` (wrong shape, NaN/Inf, negative); a polygon of fewer than 3 vertices gives no
      width (unknown), as it encloses no area.
    """
    raw = np.asarray(feature["polyline"], np.float64)[:, :2]
    keep = dedupe_mask(raw)
    count = len(polyline)
    if int(keep.sum()) != count:
        raise ValueError(f"{where}: polyline has {int(keep.sum())} distinct points, the lane "
                         f"given has {count}")
    half = np.full(count, DEFAULT_HALF_WIDTH_M)
    known = np.zeros(count, bool)
    if "width" in feature:
        width = _checked(feature["width"], f"{where}['width']", (len(raw), 2),
                         nonnegative=True)[keep]
        positive = width > 0.0
        known = positive.any(axis=1)
        half = np.where(known, (width * positive).sum(axis=1) / np.maximum(positive.sum(1), 1),
                        DEFAULT_HALF_WIDTH_M)
    elif "lane_width_m" in feature:
        value = float(_checked(feature["lane_width_m"], f"{where}['lane_width_m']", (),
                               nonnegative=True))
        known = np.full(count, value > 0.0)
        half = np.full(count, value / 2.0 if value > 0.0 else DEFAULT_HALF_WIDTH_M)
    elif "polygon" in feature and count >= 2:
        ring = _checked(feature["polygon"], f"{where}['polygon']", (None, None))
        if ring.shape[0] >= 3 and ring.shape[1] >= 2:
            outline = close_ring(ring[:, :2])
            left, right = side_extents(polyline, outline[:-1], outline[1:], LANE_RAY_CAP_M)
            hit_left, hit_right = left < LANE_RAY_CAP_M, right < LANE_RAY_CAP_M
            hits = hit_left.astype(int) + hit_right.astype(int)
            known = hits > 0
            total = np.where(hit_left, left, 0.0) + np.where(hit_right, right, 0.0)
            half = np.where(known, total / np.maximum(hits, 1), DEFAULT_HALF_WIDTH_M)
    half = np.where(known, np.clip(half, MIN_HALF_WIDTH_M, MAX_HALF_WIDTH_M), half)
    return half, known


def _checked(value, where: str, shape: tuple[int | None, ...], *, nonnegative: bool = False
             ) -> np.ndarray:
    """float64 array of `shape` (None: any size), finite (and >= 0 when `nonnegative`)."""
    try:
        array = np.asarray(value, np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where}: not numeric ({err})") from None
    if array.ndim != len(shape) or any(s is not None and s != a
                                       for s, a in zip(shape, array.shape)):
        expected = tuple("N" if s is None else s for s in shape)
        raise ValueError(f"{where} has shape {array.shape}, expected {expected}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{where} contains NaN or Inf")
    if nonnegative and np.any(array < 0.0):
        raise ValueError(f"{where} has negative values")
    return array


# ------------------------------------------------------------------------------ road edges


def road_edges(map_features: Mapping) -> list[np.ndarray]:
    """Road-edge polylines (K x (N_i >= 2, 2) float64, map frame): ROAD_EDGE_TYPES features
    and nuScenes drivable-area outlines (closed). Raises ValueError naming the feature for a
    malformed polyline."""
    edges = []
    for key, feature in map_features.items():
        outline = str(key).startswith(OUTLINE_PREFIX)
        if feature.get("type") not in ROAD_EDGE_TYPES and not outline:
            continue
        if "polyline" not in feature:
            raise ValueError(f"map_features[{key!r}]: road edge without 'polyline'")
        line = _checked(feature["polyline"], f"map_features[{key!r}]['polyline']",
                        (None, None))
        if line.shape[1] < 2:
            raise ValueError(f"map_features[{key!r}]['polyline'] has shape {line.shape}, "
                             "expected (N, 2 or 3)")
        line = line[:, :2]
        line = close_ring(line) if outline else line
        if len(line) >= 2:
            edges.append(line)
    return edges


def close_ring(ring: np.ndarray) -> np.ndarray:
    """A closed outline (N + 1, 2): the ring with its first vertex repeated at the end
    (unchanged when already closed)."""
    if len(ring) and np.linalg.norm(ring[0] - ring[-1]) > 1e-9:
        return np.concatenate([ring, ring[:1]])
    return ring


def ray_distances(origins: np.ndarray, directions: np.ndarray, seg_start: np.ndarray,
                  seg_end: np.ndarray, cap: float) -> np.ndarray:
    """(R,) m from each ray origin (R, 2) along its unit direction (R, 2) to the first of the
    segments (E, 2) -> (E, 2) it crosses; `cap` when none does within `cap`."""
    out = np.full(len(origins), float(cap))
    if len(seg_start) == 0:
        return out
    edge = seg_end - seg_start  # (E, 2)
    for lo in range(0, len(origins), _RAY_CHUNK):
        p, d = origins[lo: lo + _RAY_CHUNK], directions[lo: lo + _RAY_CHUNK]
        rel = seg_start[None] - p[:, None]  # (r, E, 2)
        denom = d[:, None, 0] * edge[None, :, 1] - d[:, None, 1] * edge[None, :, 0]
        safe = np.where(np.abs(denom) > 1e-12, denom, 1.0)
        along = (rel[..., 0] * edge[None, :, 1] - rel[..., 1] * edge[None, :, 0]) / safe
        fraction = (rel[..., 0] * d[:, None, 1] - rel[..., 1] * d[:, None, 0]) / safe
        hit = (np.abs(denom) > 1e-12) & (along >= 0.0) & (fraction >= 0.0) & (fraction <= 1.0)
        out[lo: lo + _RAY_CHUNK] = np.minimum(
            np.where(hit, along, np.inf).min(axis=1, initial=np.inf), cap)
    return out


def side_extents(points: np.ndarray, seg_start: np.ndarray, seg_end: np.ndarray, cap: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Left and right extents (N,) m of a polyline (N >= 2, 2): ray_distances along the unit
    normals (direction by central differences) to the segments (E, 2) -> (E, 2)."""
    normal = _left_normals(points)
    left = ray_distances(points, normal, seg_start, seg_end, cap)
    right = ray_distances(points, -normal, seg_start, seg_end, cap)
    return left, right


def _left_normals(points: np.ndarray) -> np.ndarray:
    """(N, 2) unit left normals of a polyline (N >= 2, 2) (central differences)."""
    tangent = np.gradient(points, axis=0)
    tangent = tangent / np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    return np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)


# ------------------------------------------------------------------------------ corridors


def corridor_quads(lanes: Sequence[np.ndarray], edges: Sequence[np.ndarray],
                   driven: np.ndarray, *, count: int, spacing: float, cap: float,
                   radius: float) -> tuple[np.ndarray, int]:
    """Road corridors near a driven path as quads (module docstring, point 2).

    Args:
      lanes: L x (N_i, 2) drivable lane centrelines, map frame (m).
      edges: K x (M_i >= 2, 2) road-edge polylines (road_edges), same frame.
      driven: (D >= 1, 2) the ego's logged positions the corridors must surround.
      count: the most quads returned (the nearest to `driven` are kept).
      spacing: m between lane samples (<=; ends kept). cap: m, the largest extent per side.
      radius: m, a quad is kept when its lane segment's midpoint lies this close to `driven`.
    Returns (quads (G <= count, 4, 2) float64 [left_i, left_i+1, right_i+1, right_i], number of
      quads within the radius dropped by `count`). No edges: no quads.
    """
    pieces = [_sampled(line, spacing) for line in lanes if len(line) >= 2]
    if not edges or not len(driven) or not pieces:
        return np.zeros((0, 4, 2)), 0
    samples = np.concatenate(pieces)  # (S, 2)
    normals = np.concatenate([_left_normals(p) for p in pieces])
    # Quad k joins samples a[k] and a[k] + 1 of one lane: every sample but a lane's last.
    a = np.setdiff1d(np.arange(len(samples)), np.cumsum([len(p) for p in pieces]) - 1)
    middle = 0.5 * (samples[a] + samples[a + 1])
    distance = _nearest_distance(middle, driven)
    inside = np.flatnonzero(distance <= radius)
    chosen = inside[np.argsort(distance[inside], kind="stable")[:count]]
    cut = len(inside) - len(chosen)
    if not len(chosen):
        return np.zeros((0, 4, 2)), cut
    chosen = np.sort(chosen)
    used = np.unique(np.concatenate([a[chosen], a[chosen] + 1]))
    seg_start, seg_end = _segments_near(edges, samples[used], cap)
    left = np.zeros(len(samples))
    right = np.zeros(len(samples))
    left[used] = ray_distances(samples[used], normals[used], seg_start, seg_end, cap)
    right[used] = ray_distances(samples[used], -normals[used], seg_start, seg_end, cap)
    i, j = a[chosen], a[chosen] + 1
    quads = np.stack([samples[i] + left[i, None] * normals[i],
                      samples[j] + left[j, None] * normals[j],
                      samples[j] - right[j, None] * normals[j],
                      samples[i] - right[i, None] * normals[i]], axis=1)
    return quads, cut


def _sampled(line: np.ndarray, spacing: float) -> np.ndarray:
    """A polyline (N >= 2, 2) resampled evenly by arc length, at most `spacing` apart, ends
    kept: (ceil(length / spacing) + 1, 2)."""
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    stations = np.linspace(0.0, along[-1], int(np.ceil(along[-1] / spacing)) + 1)
    if len(stations) < 2:
        stations = np.array([0.0, along[-1]])
    return np.stack([np.interp(stations, along, line[:, 0]),
                     np.interp(stations, along, line[:, 1])], axis=-1)


def _nearest_distance(points: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(P,) distance from each point (P, 2) to the nearest target (D, 2) (chunked)."""
    out = np.empty(len(points))
    for lo in range(0, len(points), _RAY_CHUNK):
        gap = points[lo: lo + _RAY_CHUNK, None] - targets[None]
        out[lo: lo + _RAY_CHUNK] = np.sqrt(np.min(np.sum(gap * gap, axis=-1), axis=1))
    return out


def _segments_near(edges: Sequence[np.ndarray], points: np.ndarray, reach: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Edge segments (E, 2) -> (E, 2) whose bounding box meets the points' bounding box grown
    by `reach` (the only ones a ray of length <= reach from a point can cross)."""
    low, high = points.min(axis=0) - reach, points.max(axis=0) + reach
    start = np.concatenate([e[:-1] for e in edges])
    end = np.concatenate([e[1:] for e in edges])
    near = np.all((np.maximum(start, end) >= low) & (np.minimum(start, end) <= high), axis=1)
    return start[near], end[near]

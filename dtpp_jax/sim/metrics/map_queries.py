"""Point-set queries on a MetricMap: lane membership, drivable-area distance, connectivity.

Every query takes a set of points (P, 2) at once (the map's segment data are computed once,
then broadcast over points and lanes), so a whole rollout is one call. Membership and
drivable distances are plain elementwise work plus a min (no gathers), which XLA fuses.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from dtpp_jax.geometry import FAR_DISTANCE_M
from dtpp_jax.sim import geometry
from dtpp_jax.sim.metrics.containers import MetricMap

# Lanes whose end and start are this close are connected (one continues the other), m.
CONNECTION_DISTANCE = 0.5


def _segment_terms(points, lane_map: MetricMap):
    """Per point, lane and segment: foot parameter t and distance (P, L, S), FAR if unusable."""
    lanes, valid = lane_map.lane_centerlines, lane_map.lane_valid
    start, delta = lanes[:, :-1], lanes[:, 1:] - lanes[:, :-1]  # (L, S, 2)
    length_sq = jnp.maximum(jnp.sum(delta * delta, axis=-1), 1e-12)  # (L, S)
    usable = geometry.segments_valid(valid.T).T  # (L, S)
    rel_x = points[:, 0, None, None] - start[None, :, :, 0]  # (P, L, S)
    rel_y = points[:, 1, None, None] - start[None, :, :, 1]
    t = jnp.clip((rel_x * delta[None, :, :, 0] + rel_y * delta[None, :, :, 1]) / length_sq[None], 0.0, 1.0)
    distance = jnp.hypot(rel_x - t * delta[None, :, :, 0], rel_y - t * delta[None, :, :, 1])
    return t, jnp.where(usable[None], distance, FAR_DISTANCE_M)


def lane_gaps(points, lane_map: MetricMap):
    """(P, L) m: distance of each point (P, 2) beyond each lane's edge (<= 0: in the lane).

    A point is in a lane when it lies within the (interpolated) half width of some segment.
    """
    t, distance = _segment_terms(points, lane_map)
    widths = lane_map.lane_half_widths
    half_width = widths[None, :, :-1] + t * (widths[None, :, 1:] - widths[None, :, :-1])
    return jnp.min(distance - half_width, axis=-1)


def lane_projections(points, lane_map: MetricMap):
    """Project points (P, 2) on every lane centreline (nearest segment per lane).

    Returns dict of (P, L) arrays: `distance` (m, FAR for an unusable lane), `s` (arc length
    of the foot point, m), `inside` (bool, the point is in the lane, see lane_gaps).
    """
    t, distance = _segment_terms(points, lane_map)
    segment = jnp.argmin(distance, axis=-1)[..., None]  # (P, L, 1)
    arclength = jax.vmap(geometry.polyline_arclength)(lane_map.lane_centerlines, lane_map.lane_valid)
    seg_t = jnp.take_along_axis(t, segment, axis=-1)[..., 0]
    near = jnp.take_along_axis(arclength[None], segment, axis=-1)[..., 0]
    far = jnp.take_along_axis(arclength[None], segment + 1, axis=-1)[..., 0]
    return {"distance": jnp.take_along_axis(distance, segment, axis=-1)[..., 0],
            "s": near + seg_t * (far - near), "inside": lane_gaps(points, lane_map) <= 0.0}


def distance_outside_drivable(points, lane_map: MetricMap):
    """(P,) m: how far each point (P, 2) lies outside the drivable area (0 inside)."""
    lane_gap = jnp.maximum(jnp.min(lane_gaps(points, lane_map), axis=-1), 0.0)
    per_polygon = jax.vmap(jax.vmap(_polygon_gap, in_axes=(None, 0, 0)), in_axes=(0, None, None))
    polygon_gap = jnp.min(per_polygon(points, lane_map.drivable_polygons,
                                      lane_map.drivable_polygons_valid), axis=-1)
    return jnp.minimum(lane_gap, polygon_gap)


def _polygon_gap(point, vertices, valid):
    inside = geometry.point_in_polygon(point, vertices, valid)
    return jnp.where(inside, 0.0, geometry.distance_to_polygon_boundary(point, vertices, valid))


def lane_connections(lane_map: MetricMap):
    """(L, L) bool: lane i equals lane j or one ends within CONNECTION_DISTANCE of the other's start."""
    count = jnp.sum(lane_map.lane_valid, axis=-1)
    rows = jnp.arange(count.shape[0])
    starts = lane_map.lane_centerlines[:, 0]
    ends = lane_map.lane_centerlines[rows, jnp.maximum(count - 1, 0)]
    end_to_start = jnp.linalg.norm(ends[:, None, :] - starts[None, :, :], axis=-1) <= CONNECTION_DISTANCE
    usable = count >= 2
    linked = end_to_start | end_to_start.T | jnp.eye(count.shape[0], dtype=bool)
    return linked & usable[:, None] & usable[None, :]


def within_one_lane(corners, lane_map: MetricMap):
    """(T,) bool: all four corners (T, 4, 2) lie in one lane or in lanes connected to it."""
    steps = corners.shape[0]
    inside = lane_gaps(corners.reshape(steps * 4, 2), lane_map) <= 0.0
    inside = inside.reshape(steps, 4, -1)  # (T, 4, L)
    connections = lane_connections(lane_map).astype(jnp.float32)
    # covered[t, c, l]: corner c is in lane l or in a lane connected to l.
    covered = jnp.einsum("tcm,lm->tcl", inside.astype(jnp.float32), connections) > 0.0
    return jnp.any(jnp.all(covered, axis=1), axis=-1)


def in_intersection(points, lane_map: MetricMap):
    """(P,) bool: each point (P, 2) lies in an intersection lane."""
    inside = lane_gaps(points, lane_map) <= 0.0
    return jnp.any(inside & lane_map.lane_in_intersection[None, :], axis=-1)

"""Point queries on a MetricMap: lane membership, drivable-area distance, lane connectivity.

All functions take one point (2,) or a few corners (4, 2) and the map (shapes in
types.MetricMap); vmap them over time steps.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from dtpp_jax.sim import geometry
from dtpp_jax.sim.metrics.types import MetricMap

# Lanes whose end and start are this close are connected (one continues the other), m.
CONNECTION_DISTANCE = 0.5


def lane_projections(point, lane_map: MetricMap):
    """Projection of a point (2,) on every lane: dict of (L,) arrays (see project_to_polyline)
    plus `half_width` (L,) m at the foot point and `inside` (L,) bool (within the half width)."""
    projection = jax.vmap(geometry.project_to_polyline, in_axes=(None, 0, 0))(
        point, lane_map.lane_centerlines, lane_map.lane_valid)
    segment, fraction = projection["segment"], projection["fraction"]
    widths = lane_map.lane_half_widths
    rows = jnp.arange(widths.shape[0])
    half_width = widths[rows, segment] + fraction * (widths[rows, segment + 1] - widths[rows, segment])
    projection["half_width"] = half_width
    projection["inside"] = projection["distance"] <= half_width
    return projection


def distance_outside_drivable(point, lane_map: MetricMap):
    """How far (m, >= 0) a point (2,) lies outside the drivable area (0 inside)."""
    lanes = lane_projections(point, lane_map)
    lane_gap = jnp.min(jnp.maximum(lanes["distance"] - lanes["half_width"], 0.0))
    inside = jax.vmap(geometry.point_in_polygon, in_axes=(None, 0, 0))(
        point, lane_map.drivable_polygons, lane_map.drivable_polygons_valid)
    boundary = jax.vmap(geometry.distance_to_polygon_boundary, in_axes=(None, 0, 0))(
        point, lane_map.drivable_polygons, lane_map.drivable_polygons_valid)
    polygon_gap = jnp.min(jnp.where(inside, 0.0, boundary))
    return jnp.minimum(lane_gap, polygon_gap)


def lane_connections(lane_map: MetricMap):
    """(L, L) bool: lane i equals lane j or one ends within CONNECTION_DISTANCE of the other's start."""
    count = jnp.sum(lane_map.lane_valid, axis=-1)
    rows = jnp.arange(count.shape[0])
    starts = lane_map.lane_centerlines[:, 0]
    ends = lane_map.lane_centerlines[rows, jnp.maximum(count - 1, 0)]
    end_to_start = jnp.linalg.norm(ends[:, None, :] - starts[None, :, :], axis=-1) <= CONNECTION_DISTANCE
    usable = count >= 2
    linked = (end_to_start | end_to_start.T | jnp.eye(count.shape[0], dtype=bool))
    return linked & usable[:, None] & usable[None, :]


def within_one_lane(corners, lane_map: MetricMap, connections=None):
    """() bool: every corner (4, 2) lies in one lane or a lane connected to it."""
    if connections is None:
        connections = lane_connections(lane_map)
    inside = jax.vmap(lambda c: lane_projections(c, lane_map)["inside"])(corners)  # (4, L)
    # covered[c, l]: corner c is in lane l or in a lane connected to l.
    covered = jnp.any(inside[:, None, :] & connections[None, :, :], axis=-1)
    return jnp.any(jnp.all(covered, axis=0))


def in_intersection(point, lane_map: MetricMap):
    """() bool: the point (2,) lies in an intersection lane."""
    return jnp.any(lane_projections(point, lane_map)["inside"] & lane_map.lane_in_intersection)

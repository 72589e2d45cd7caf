"""Planar geometry for the simulator: oriented boxes, polylines, polygons (angles, frames
and the far stand-ins: dtpp_jax.geometry).

Units: metres and radians; headings counter-clockwise from +x. Every function works on one
element (shapes below) and is meant to be `jax.vmap`ped; none calls `jax.jit`.
A box is a (5,) array [x_centre, y_centre, yaw, length, width].
"""
from __future__ import annotations

import jax.numpy as jnp

from dtpp_jax.geometry import FAR_DISTANCE_M, wrap_angle


def heading_vector(yaw):
    """Unit vector of a heading: (...,) rad -> (..., 2)."""
    return jnp.stack([jnp.cos(yaw), jnp.sin(yaw)], axis=-1)


def make_box(x, y, yaw, length, width):
    """Stack scalars (or equal-shape arrays) into boxes (..., 5)."""
    return jnp.stack(jnp.broadcast_arrays(x, y, yaw, length, width), axis=-1)


def box_corners(box):
    """Corners of a box (5,) -> (4, 2): front-left, front-right, rear-right, rear-left."""
    forward = heading_vector(box[2]) * (0.5 * box[3])
    left = heading_vector(box[2] + 0.5 * jnp.pi) * (0.5 * box[4])
    centre = box[:2]
    return jnp.stack([centre + forward + left, centre + forward - left,
                      centre - forward - left, centre - forward + left])


def boxes_overlap(box_a, box_b):
    """Separating-axis test of two oriented rectangles (5,) each -> () bool.

    Touching counts as overlap (like shapely's `intersects`); a zero length or width is
    allowed (a segment). Candidate axes are the two box axes of each rectangle.
    """
    return oriented_overlap(box_a[:2], heading_vector(box_a[2]), 0.5 * box_a[3:5],
                            box_b[:2], heading_vector(box_b[2]), 0.5 * box_b[3:5])


def oriented_overlap(centre_a, forward_a, half_a, centre_b, forward_b, half_b):
    """Separating-axis test from precomputed frames; broadcasts over equal-rank leading dims.

    Args: centres (..., 2) m, unit heading vectors (..., 2), half extents (..., 2)
    [half length, half width] m. Returns (...) bool (touching counts as overlap).
    No trigonometry, so callers can hoist the heading vectors out of large pair grids.
    """
    offset = centre_b - centre_a
    left_a = jnp.stack([-forward_a[..., 1], forward_a[..., 0]], axis=-1)
    left_b = jnp.stack([-forward_b[..., 1], forward_b[..., 0]], axis=-1)
    cos = jnp.abs(jnp.sum(forward_a * forward_b, axis=-1))  # |cos| of the relative heading
    sin = jnp.abs(jnp.sum(forward_a * left_b, axis=-1))  # |sin|
    la, wa, lb, wb = half_a[..., 0], half_a[..., 1], half_b[..., 0], half_b[..., 1]
    along = lambda axis: jnp.abs(jnp.sum(offset * axis, axis=-1))  # noqa: E731
    return ((along(forward_a) <= la + lb * cos + wb * sin)
            & (along(left_a) <= wa + lb * sin + wb * cos)
            & (along(forward_b) <= lb + la * cos + wa * sin)
            & (along(left_b) <= wb + la * sin + wa * cos))


def separating_axes(box_a, box_b):
    """Candidate axes (4, 2) of two boxes (5,) and the summed half-extents (4,) along them.

    The boxes overlap iff |axes @ (centre_b - centre_a)| <= reach on every axis; translating
    either box keeps axes and reach, so moving boxes reuse them (time-to-collision).
    """
    axes = jnp.stack([heading_vector(box_a[2]), heading_vector(box_a[2] + 0.5 * jnp.pi),
                      heading_vector(box_b[2]), heading_vector(box_b[2] + 0.5 * jnp.pi)])
    return axes, _projected_radius(box_a, axes) + _projected_radius(box_b, axes)


def _projected_radius(box, axes):
    """Half-extent of a box (5,) along unit axes (K, 2) -> (K,)."""
    forward = axes @ heading_vector(box[2])
    left = axes @ heading_vector(box[2] + 0.5 * jnp.pi)
    return 0.5 * box[3] * jnp.abs(forward) + 0.5 * box[4] * jnp.abs(left)


def segments_valid(valid):
    """Segment k joins points k and k+1: (Q,) bool -> (Q-1,) bool."""
    return valid[:-1] & valid[1:]


def polyline_arclength(points, valid):
    """Cumulative arc length of a polyline (Q, 2) with prefix mask (Q,) -> (Q,) m.

    Invalid segments add nothing, so the values after the valid prefix stay constant.
    """
    step = jnp.linalg.norm(points[1:] - points[:-1], axis=-1)
    step = jnp.where(segments_valid(valid), step, 0.0)
    return jnp.concatenate([jnp.zeros((1,), points.dtype), jnp.cumsum(step)])


def project_to_polyline(point, points, valid):
    """Closest point of a polyline to `point`.

    Args:
      point: (2,) m. points: (Q, 2) m. valid: (Q,) bool, a prefix (padding at the end).
    Returns dict of () arrays: `distance` (m, FAR_DISTANCE_M without a valid segment), `s` (arc length of
    the foot point, m), `lateral` (signed offset, + left of the direction of travel, m),
    `heading` (segment heading, rad), `segment` (int index), `fraction` (foot position in
    the segment, [0, 1]).
    """
    start, end = points[:-1], points[1:]
    delta = end - start
    length_sq = jnp.sum(delta * delta, axis=-1)
    t = jnp.sum((point[None, :] - start) * delta, axis=-1) / jnp.maximum(length_sq, 1e-12)
    t = jnp.clip(t, 0.0, 1.0)
    foot = start + t[:, None] * delta
    distance = jnp.linalg.norm(point[None, :] - foot, axis=-1)
    distance = jnp.where(segments_valid(valid), distance, FAR_DISTANCE_M)
    segment = jnp.argmin(distance)
    along = polyline_arclength(points, valid)[segment] + t[segment] * jnp.sqrt(length_sq[segment])
    seg_delta = delta[segment]
    rel = point - start[segment]
    cross = seg_delta[0] * rel[1] - seg_delta[1] * rel[0]
    return {"distance": distance[segment], "s": along,
            "lateral": jnp.where(cross >= 0.0, 1.0, -1.0) * distance[segment],
            "heading": jnp.arctan2(seg_delta[1], seg_delta[0]), "segment": segment,
            "fraction": t[segment]}


def point_in_polygon(point, vertices, valid):
    """Even-odd test of a point (2,) in a simple polygon (V, 2) with prefix mask (V,) -> bool.

    The polygon closes from its last valid vertex back to vertex 0; fewer than 3 valid
    vertices give False.
    """
    start, end = vertices, _next_vertices(vertices, valid)
    straddles = (start[:, 1] > point[1]) != (end[:, 1] > point[1])
    denom = jnp.where(end[:, 1] == start[:, 1], 1.0, end[:, 1] - start[:, 1])
    x_cross = start[:, 0] + (point[1] - start[:, 1]) * (end[:, 0] - start[:, 0]) / denom
    crossings = jnp.sum(valid & straddles & (point[0] < x_cross))
    return (jnp.sum(valid) >= 3) & (crossings % 2 == 1)


def distance_to_polygon_boundary(point, vertices, valid):
    """Distance (m) from a point (2,) to the boundary of a polygon (V, 2), mask (V,) -> ()."""
    start, end = vertices, _next_vertices(vertices, valid)
    delta = end - start
    t = jnp.sum((point[None, :] - start) * delta, axis=-1) / jnp.maximum(
        jnp.sum(delta * delta, axis=-1), 1e-12)
    foot = start + jnp.clip(t, 0.0, 1.0)[:, None] * delta
    distance = jnp.linalg.norm(point[None, :] - foot, axis=-1)
    return jnp.min(jnp.where(valid, distance, FAR_DISTANCE_M))


def _next_vertices(vertices, valid):
    """Vertex i+1 for every i, closing the valid prefix back to vertex 0: (V, 2)."""
    following = jnp.roll(vertices, -1, axis=0)
    following_valid = jnp.roll(valid, -1)
    return jnp.where(following_valid[:, None] & (jnp.arange(valid.shape[0]) < valid.shape[0] - 1)[:, None],
                     following, vertices[0][None, :])


def angle_between(direction_yaw, vector):
    """Unsigned angle (rad, [0, pi]) between a heading (rad) and a vector (2,) -> ()."""
    return jnp.abs(wrap_angle(jnp.arctan2(vector[1], vector[0]) - direction_yaw))

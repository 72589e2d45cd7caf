"""Path lookups of the baselines and the choice of their route centreline.

A path is (S, 4) [x, y, yaw, curvature] with a prefix mask (S,): sample k lies at arc length
k * spacing (m); a pose at any arc length is linearly interpolated, with straight
extrapolation before the start and past the last valid sample. Ego frame throughout.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from dtpp_jax.geometry import FAR_SQUARED_DISTANCE_M2, wrap_angle
from dtpp_jax.scene import Scene
from dtpp_jax.sim import geometry

# Coarse step (samples) of the nearest-sample searches along a path.
PROJECTION_STRIDE = 10


def path_usable(path_valid):
    """(S,) bool prefix mask -> () bool: at least one segment to follow."""
    return path_valid[0] & path_valid[1]


def path_pose(path, path_valid, station, *, spacing: float):
    """Interpolated pose (3,) [x, y, yaw] (m, rad) on a path at arc length `station` () m.

    Sample k lies at k * spacing and the yaw is interpolated from the stored headings
    (sim.idm.path_pose instead measures the polyline and uses chord headings)."""
    last_segment = jnp.maximum(jnp.sum(path_valid) - 2, 0)
    position = station / spacing
    start = jnp.clip(jnp.floor(position).astype(jnp.int32), 0, last_segment)
    fraction = position - start
    here, after = path[start], path[start + 1]
    xy = here[:2] + fraction * (after[:2] - here[:2])
    turn = wrap_angle(after[2] - here[2])
    yaw = wrap_angle(here[2] + jnp.clip(fraction, 0.0, 1.0) * turn)
    return jnp.concatenate([xy, yaw[None]])


def project_on_path(points, path, path_valid, *, spacing: float):
    """Station (N,) m, lateral offset (N,) m (+ left) and unit tangent (N, 2) of points
    (N, 2) w.r.t. a path (nearest valid sample, refined along its tangent).

    The nearest sample is searched coarse to fine (every PROJECTION_STRIDE-th sample, then
    the samples around the coarse winner): exact for paths that do not double back within
    PROJECTION_STRIDE samples.
    """
    num_samples = path.shape[0]
    coarse = jnp.arange(0, num_samples, PROJECTION_STRIDE)
    near_coarse = coarse[nearest_sample(points, path[coarse, :2], path_valid[coarse])]
    window = jnp.arange(-PROJECTION_STRIDE, PROJECTION_STRIDE + 1)
    candidates = jnp.clip(near_coarse[:, None] + window[None, :], 0, num_samples - 1)  # (N, W)
    distance_sq = jnp.where(path_valid[candidates],
                            squared_distances(points, path[candidates, 0], path[candidates, 1]),
                            FAR_SQUARED_DISTANCE_M2)
    nearest = jnp.take_along_axis(candidates, jnp.argmin(distance_sq, axis=-1)[:, None], axis=1)[:, 0]
    tangent = geometry.heading_vector(path[nearest, 2])
    offset = points - path[nearest, :2]
    station = nearest * spacing + jnp.sum(offset * tangent, axis=-1)
    lateral = tangent[:, 0] * offset[:, 1] - tangent[:, 1] * offset[:, 0]
    return station, lateral, tangent


def nearest_sample(points, samples, samples_valid):
    """Index (N,) of the nearest valid sample (K, 2) to each point (N, 2)."""
    shape = (points.shape[0], samples.shape[0])
    distance_sq = squared_distances(points, jnp.broadcast_to(samples[None, :, 0], shape),
                                    jnp.broadcast_to(samples[None, :, 1], shape))
    return jnp.argmin(jnp.where(samples_valid[None, :], distance_sq, FAR_SQUARED_DISTANCE_M2), axis=-1)


def squared_distances(points, x, y):
    """Squared distances (N, K) of points (N, 2) to targets with coordinates x, y (N, K).

    x and y stay apart: (N, K) planes vectorise far better than a trailing axis of 2."""
    dx, dy = points[:, 0, None] - x, points[:, 1, None] - y
    return dx * dx + dy * dy


def lateral_profile(station, start_station, start_lateral, target, blend_length):
    """Blended lateral offset l(s) and its slope dl/ds at `station` (any shape, m).

    Smoothstep from `start_lateral` at `start_station` to `target` over `blend_length` m.
    """
    u = jnp.clip((station - start_station) / blend_length, 0.0, 1.0)
    change = target - start_lateral
    lateral = start_lateral + change * u * u * (3.0 - 2.0 * u)
    slope = change * 6.0 * u * (1.0 - u) / blend_length
    return lateral, slope


# ----------------------------------------------------------------------------- route


def on_lanes(samples, lanes, lanes_valid, *, match_distance: float, match_heading: float):
    """(K,) bool: each path sample (K, >= 3) [x, y, yaw, ..] lies within `match_distance` m
    of a valid segment of `lanes` (L, Q, >= 2) (valid where both end points are, (L, Q))
    running within `match_heading` rad of the sample's yaw."""
    start = lanes[:, :-1, :2].reshape(-1, 2)
    delta = (lanes[:, 1:, :2] - lanes[:, :-1, :2]).reshape(-1, 2)
    segment_valid = (lanes_valid[:, :-1] & lanes_valid[:, 1:]).reshape(-1)
    length_sq = jnp.maximum(jnp.sum(delta * delta, axis=-1), 1e-12)
    # x and y kept apart: (K, G) planes vectorise far better than a trailing axis of 2.
    rel_x = samples[:, 0, None] - start[None, :, 0]
    rel_y = samples[:, 1, None] - start[None, :, 1]
    along = rel_x * delta[None, :, 0] + rel_y * delta[None, :, 1]
    t = jnp.clip(along / length_sq[None, :], 0.0, 1.0)
    # |rel - t d|^2 without materialising the foot points.
    distance_sq = rel_x * rel_x + rel_y * rel_y - 2.0 * t * along + t * t * length_sq[None, :]
    # Aligned: cos(segment direction - sample yaw) >= cos(match_heading).
    cos_turn = (delta[None, :, 0] * jnp.cos(samples[:, 2, None])
                + delta[None, :, 1] * jnp.sin(samples[:, 2, None])) / jnp.sqrt(length_sq)[None, :]
    near = (distance_sq <= match_distance ** 2) & (cos_turn >= jnp.cos(match_heading))
    return jnp.any(near & segment_valid[None, :], axis=-1)


def coarse_samples(path, path_valid, *, spacing: float, length: float, stride: int):
    """Every `stride`-th sample within `length` m of the path start: indices (K,), samples
    (K, 4) and their validity (K,)."""
    count = min(round(length / spacing) // stride + 1, -(-path.shape[0] // stride))
    index = jnp.arange(count) * stride
    return index, path[index], path_valid[index]


def route_coverage(scene: Scene, *, spacing: float, match_distance: float,
                   match_heading: float, check_length: float, stride: int):
    """(P,) fraction of each path's checked samples that lie on a route lane.

    Checked: every `stride`-th valid sample within `check_length` m of the path start; on a
    route lane: on_lanes(.., scene.route_lanes). 0 for a padding path.
    """
    def coverage(path, path_valid):
        _, samples, checked = coarse_samples(path, path_valid, spacing=spacing,
                                             length=check_length, stride=stride)
        hits = on_lanes(samples, scene.route_lanes, scene.route_lanes_valid,
                        match_distance=match_distance, match_heading=match_heading) & checked
        return jnp.sum(hits) / jnp.maximum(jnp.sum(checked), 1)

    return jax.vmap(coverage)(scene.paths, scene.paths_valid)


def route_centreline(scene: Scene, *, spacing: float, match_distance: float,
                     match_heading: float, check_length: float, stride: int, margin: float):
    """The path (S, 4), its mask (S,) and index () int32 of the scene path that follows the
    route lanes: the planner's first path unless another covers more than `margin` more of
    its checked samples (route_coverage); without route lanes, the first path."""
    coverage = route_coverage(scene, spacing=spacing, match_distance=match_distance,
                              match_heading=match_heading, check_length=check_length,
                              stride=stride)
    usable = jax.vmap(path_usable)(scene.paths_valid)
    best = jnp.argmax(jnp.where(usable, coverage, -1.0)).astype(jnp.int32)
    first_kept = usable[0] & (coverage[best] <= coverage[0] + margin)
    best = jnp.where(first_kept, 0, best).astype(jnp.int32)
    return scene.paths[best], scene.paths_valid[best], best

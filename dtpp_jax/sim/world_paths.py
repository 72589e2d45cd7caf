"""The closed-loop world's reference paths and expert route (host side, numpy), built once
at t0 in the world frame (dtpp_jax.sim.world_builder).

Metres, radians; world frame shifted by the world's origin.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from dtpp_jax.config import PlannerConfig, SceneConfig
from dtpp_jax.config_sim import WorldConfig
from dtpp_jax.data import paths
from dtpp_jax.data import scene_features
from dtpp_jax.data.path_search import SMOOTHING_WINDOW_M, smoothed_lane
from dtpp_jax.data.polylines import heading_and_curvature, resample_polyline, turn_between
from dtpp_jax.data.scene_features import pad_rows
from dtpp_jax.geometry import wrap_angle


ROUTE_BACK_M = 10.0  # the expert route starts this far behind the ego (reversing shows)
ROUTE_AHEAD_M = 50.0  # ... and runs on straight past the expert's last position
EXTEND_MATCH_DISTANCE_M = 1.5  # a path end lies on a lane within this distance
EXTEND_MATCH_HEADING_RAD = np.pi / 6


# ------------------------------------------------------------------------ reference paths


def world_reference_paths(prep, tracks, ego: int, t0: int, pose: np.ndarray, origin: np.ndarray,
                          route: list[int], cfg: WorldConfig, scene_cfg: SceneConfig,
                          planner_cfg: PlannerConfig) -> paths.ReferencePaths:
    """Reference paths at t0 in the world frame, as cut_sample builds them in the ego frame
    (same lanes, successors, route and obstacles) but ranked route first (paths.py
    `route_first`: the path along the route's lanes leads), then extended along the lanes
    (route lanes first) to cfg.path_samples samples."""
    lanes = prep.lanes
    lines = [p - origin for p in lanes.polylines]
    nearest = (np.minimum.reduceat(np.linalg.norm(lanes.points - origin - pose[:2], axis=1),
                                   lanes.starts) if lines else np.zeros((0,)))
    keep = np.flatnonzero(nearest <= scene_features.PATH_LANE_RADIUS_M)
    index = {int(k): i for i, k in enumerate(keep)}
    successors = [[index[j] for j in lanes.successors[k] if j in index] for k in keep]
    route_local = [index[k] for k in route if k in index] or None
    obstacles = scene_features.obstacles(tracks, ego, t0, scene_features.EgoFrame(origin=origin, yaw=0.0))
    long_cfg = dataclasses.replace(scene_cfg, path_samples=cfg.path_samples)
    ref = paths.build_paths_from_polylines(
        [lines[k] for k in keep], successors, route_local, pose, obstacles,
        scene_cfg=long_cfg, planner_cfg=planner_cfg, route_lanes=route_local,
        route_first=True)
    spacing = float(planner_cfg.path_spacing)
    out_paths, out_valid = np.zeros_like(ref.paths), np.zeros_like(ref.valid)
    for p in range(ref.paths.shape[0]):
        xy = ref.paths[p, ref.valid[p], :2].astype(np.float64)
        if len(xy) == 0:
            continue
        xy = _extend_path(xy, lines, lanes.successors, set(route), cfg.path_samples, spacing)
        yaw, kappa = heading_and_curvature(xy, spacing)
        out_paths[p, : len(xy)] = np.concatenate([xy, yaw[:, None], kappa[:, None]], axis=1)
        out_valid[p, : len(xy)] = True
    return ref.replace(paths=out_paths, valid=out_valid,
                       length_m=(out_valid.sum(axis=1) - 1).clip(0) * np.float32(spacing))


def route_following_paths(ref: paths.ReferencePaths, driven: np.ndarray, *, tolerance_m: float,
                          check_m: float, spacing: float) -> paths.ReferencePaths:
    """Keep the reference paths that follow the expert's route, as nuPlan's paths stay in
    the route's roadblocks: a path whose first `check_m` m (sampled every metre) come more
    than `tolerance_m` from the expert's driven polyline `driven` (N, 2), world frame, is
    dropped (a turn off the route); parallel lanes (a lane change) stay within it. Samples
    beyond the driven polyline's end are not checked. The kept paths move to the front in
    their order; when none follows (or tolerance_m <= 0, or the expert hardly moved), every
    path is kept."""
    if tolerance_m <= 0 or len(driven) < 2 or np.linalg.norm(driven[-1] - driven[0]) < 1.0:
        return ref
    step = max(int(round(1.0 / spacing)), 1)
    keep = []
    for p in range(ref.paths.shape[0]):
        xy = ref.paths[p, ref.valid[p], :2].astype(np.float64)
        if len(xy) == 0:
            continue
        samples = xy[: int(check_m / spacing) + 1: step]
        distance, beyond = _to_polyline(samples, driven)
        if np.all(distance[~beyond] <= tolerance_m):
            keep.append(p)
    if not keep:
        return ref
    order = keep + [p for p in range(ref.paths.shape[0]) if p not in keep]
    valid = ref.valid[order]
    valid[len(keep):] = False  # the dropped paths become padding rows
    kept = valid.any(axis=1)
    return ref.replace(
        paths=np.where(valid[..., None], ref.paths[order], 0.0).astype(ref.paths.dtype),
        valid=valid, cost=np.where(kept, ref.cost[order], np.inf).astype(ref.cost.dtype),
        length_m=np.where(kept, ref.length_m[order], 0.0).astype(ref.length_m.dtype))


def _to_polyline(points: np.ndarray, line: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M,) distance of each point (M, 2) to a polyline (N, 2) and (M,) whether its nearest
    point is the polyline's far end (the point lies beyond it)."""
    start, delta = line[:-1], np.diff(line, axis=0)
    squared = np.maximum(np.sum(delta ** 2, axis=1), 1e-12)
    t = np.clip(np.einsum("mnk,nk->mn", points[:, None] - start[None], delta) / squared, 0.0, 1.0)
    nearest = start[None] + t[..., None] * delta[None]
    distance = np.linalg.norm(nearest - points[:, None], axis=-1)
    segment = np.argmin(distance, axis=1)
    rows = np.arange(len(points))
    beyond = (segment == len(start) - 1) & (t[rows, segment] >= 1.0)
    return distance[rows, segment], beyond


def _extend_path(xy: np.ndarray, lines: list[np.ndarray], successors: list[list[int]],
                 route: set[int], total: int, spacing: float) -> np.ndarray:
    """Continue a path (M, 2) along the lane under its end (a route lane when one is there)
    and that lane's successors (route first, then the straightest) to `total` samples; as far
    as the lanes go."""
    if len(xy) >= total or len(xy) < 2:
        return xy[:total]
    end = xy[-1]
    tail = end - xy[max(len(xy) - 11, 0)]
    found = _lane_under(end, np.arctan2(tail[1], tail[0]), lines, preferred=route)
    if found is None:
        return xy
    lane, segment = found
    pieces = [end[None], lines[lane][segment + 1:]]
    need = (total - len(xy) + 1) * spacing + SMOOTHING_WINDOW_M
    reach = float(np.linalg.norm(lines[lane][-1] - end))
    visited = {lane}
    while reach < need:
        options = [j for j in successors[lane] if j not in visited and len(lines[j]) >= 2]
        if not options:
            break
        options = [j for j in options if j in route] or options
        lane = min(options, key=lambda j: abs(turn_between(lines[lane], lines[j])))
        visited.add(lane)
        pieces.append(lines[lane])
        reach += float(np.sum(np.linalg.norm(np.diff(lines[lane], axis=0), axis=1)))
    more = smoothed_lane(np.concatenate(pieces), spacing)  # starts at `end`
    return np.concatenate([xy, more[1: total - len(xy) + 1]])


def _lane_under(point: np.ndarray, heading: float, lines: list[np.ndarray], *,
                preferred: set[int] = frozenset()) -> tuple[int, int] | None:
    """(lane, segment) of the nearest lane segment within EXTEND_MATCH_DISTANCE_M of a
    point (2,) running within EXTEND_MATCH_HEADING_RAD of `heading`, among the `preferred`
    lanes when one of them qualifies (overlapping connectors: stay on the route); None when
    none does."""
    if preferred:
        found = _lane_under(point, heading, [line if k in preferred else line[:0]
                                             for k, line in enumerate(lines)])
        if found is not None:
            return found
    best, best_distance = None, EXTEND_MATCH_DISTANCE_M
    for k, line in enumerate(lines):
        if len(line) < 2 or np.min(np.abs(line - point).max(axis=1)) > 50.0:
            continue
        start, delta = line[:-1], np.diff(line, axis=0)
        t = np.clip(np.sum((point - start) * delta, 1) / np.sum(delta ** 2, 1), 0.0, 1.0)
        distance = np.linalg.norm(start + t[:, None] * delta - point, axis=1)
        aligned = np.abs(wrap_angle(np.arctan2(delta[:, 1], delta[:, 0]) - heading))
        distance = np.where(aligned <= EXTEND_MATCH_HEADING_RAD, distance, np.inf)
        j = int(np.argmin(distance))
        if distance[j] <= best_distance:
            best, best_distance = (k, j), distance[j]
    return best


def expert_route(ego_log: np.ndarray, ego_valid: np.ndarray, t0_index: int,
                 cfg: WorldConfig) -> tuple[np.ndarray, np.ndarray, int]:
    """(R, 2) expert route: the logged rear axle from t0 (points closer than the spacing
    merged), ROUTE_BACK_M behind and ROUTE_AHEAD_M past it, every route_spacing_m; (R,)
    mask; and the number of points cut by cfg.route_points."""
    rows = np.flatnonzero(ego_valid & (np.arange(len(ego_valid)) >= t0_index))
    xy, yaw = ego_log[rows, :2].astype(np.float64), ego_log[rows, 2].astype(np.float64)
    kept = [xy[0]]
    for point in xy[1:]:
        if np.linalg.norm(point - kept[-1]) >= cfg.route_spacing_m:
            kept.append(point)
    back = xy[0] - ROUTE_BACK_M * np.array([np.cos(yaw[0]), np.sin(yaw[0])])
    ahead = kept[-1] + ROUTE_AHEAD_M * np.array([np.cos(yaw[-1]), np.sin(yaw[-1])])
    line = resample_polyline(np.stack([back, *kept, ahead]), cfg.route_spacing_m)
    cut = max(0, len(line) - cfg.route_points)
    line = line[: cfg.route_points]
    valid = np.arange(cfg.route_points) < len(line)
    return pad_rows(line.astype(np.float32), cfg.route_points), valid, cut

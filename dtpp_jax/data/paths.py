"""Reference paths (host side, numpy): lane polylines -> P fixed-shape paths for the planner.

Method (REFERENCE.md section 3.1), in whatever planar frame the inputs share (the ego frame
for nuPlan feature files, the world frame in the closed-loop simulator):
1. Lanes are cleaned (repeated points dropped), resampled at the path spacing (0.1 m) and
   smoothed (`smoothed_lane`: two moving-average passes over at least SMOOTHING_WINDOW_M;
   the feature files' lane points jitter by about 0.1 m, which raw differences would turn
   into heading noise). Everything is computed around the ego (large world coordinates are
   fine) and shifted back at the end.
2. Start lanes: the allowed lanes (`start_candidates`, default all) that pass within
   `START_MAX_DISTANCE_M` of the ego, run within `START_MAX_HEADING_DIFF` of its heading and do
   not end behind it. Successor links are given or rebuilt by `geometric_successors`.
3. Depth-first search along successors collects lane chains reaching `MAX_PATH_LENGTH_M` past
   the ego (or ending at a dead end). At a fork, successors on the route are preferred.
4. For every chain and every join target d in `JOIN_TARGETS_M` (5/10/15/20 m along the lane
   from the ego's projection), a cubic Bezier leaves the ego pose along its heading and meets
   the lane tangentially at d; the lane follows. Each candidate gets the path cost
       cost = 10 * obstacle_on_path + 1 * lateral_offset + 0.1 * curvature
   obstacle_on_path: 1 when an obstacle lies within `OBSTACLE_CLEARANCE_M` of a path sample;
   lateral_offset: mean distance (m) of the path's samples in the first `COST_WINDOW_M` to the
     lane centre line (the ego's offset plus how long the join takes to reach the lane);
   curvature: sum of |curvature| (1/m) over the 0.1 m samples of the first `COST_WINDOW_M`
     (ten times the total turning in rad), which penalises abrupt joins.
   The cheapest join is kept per chain (a chain that ends within 5 m of the ego gives none).
   With `route_first` (the closed-loop world), a chain also pays
       OFF_ROUTE_WEIGHT * (metres of the chain past its first non-route lane) / MAX_PATH_LENGTH_M
   so that the path that follows the route's lanes ranks first: at an intersection every
   connector the ego's box touched is a route lane, and the sharper turn the expert took
   otherwise loses to a straighter connector on curvature alone.
5. Paths of at least `MIN_PATH_LENGTH_M` are kept when any exists; geometric duplicates are
   dropped; the P = scene_cfg.num_paths cheapest remain, resampled at planner_cfg.path_spacing
   into (P, S, 4) [x, y, yaw, curvature] with a prefix validity mask. Missing rows are padding
   (invalid, cost inf). Without any usable lane, one straight path of `MAX_PATH_LENGTH_M`
   along the ego heading is returned (its cost has no lateral term).
Units: metres, radians, curvature in 1/m (positive = turning left). The polyline helpers and
`geometric_successors` are in data.polylines; `smoothed_lane`, steps 2-5 and their constants
in data.path_search.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
from flax import struct

from dtpp_jax.config import PlannerConfig, SceneConfig
from dtpp_jax.data.path_search import (LaneCache, join_candidates, select_paths, start_lanes,
                                       straight_cost, straight_path)
from dtpp_jax.data.polylines import (check_polylines, heading_and_curvature, line_lengths,
                                     successors_of)

MIN_LANE_LENGTH_M = 0.5


@struct.dataclass
class ReferencePaths:
    """P reference paths of one scene (numpy, host side).

    Fields:
      paths: (P, S, 4) f32 [x, y, yaw, curvature] every path_spacing metres of arc length;
        m, rad (wrapped to (-pi, pi]), 1/m. Invalid samples are zero.
      valid: (P, S) bool, a prefix of each row; a row is padding iff valid[p, 0] is False.
      cost: (P,) f32 path cost (module docstring), ascending over valid rows; inf for padding.
      length_m: (P,) f32 arc length of each valid path (m); 0 for padding.
    """

    paths: np.ndarray
    valid: np.ndarray
    cost: np.ndarray
    length_m: np.ndarray


# ----------------------------------------------------------------------------- input checks


def _check_array(value, name: str, shape: tuple) -> np.ndarray:
    arr = np.asarray(value, np.float64)
    if arr.ndim != len(shape) or any(s is not None and s != v for s, v in zip(shape, arr.shape)):
        text = str(tuple("n" if s is None else s for s in shape)).replace("'", "")
        raise ValueError(f"{name} has shape {arr.shape}, expected {text}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or Inf")
    return arr


def _check_successors(successors: Sequence[Sequence[int]] | None, count: int) -> None:
    if successors is None:
        return
    if len(successors) != count:
        raise ValueError(f"successors has {len(successors)} entries, expected one list per "
                         f"polyline ({count})")
    for i, row in enumerate(successors):
        _check_lane_ids(row, count, f"successors[{i}]")


def _check_lane_ids(ids: Sequence[int] | None, count: int, name: str) -> None:
    if ids is None:
        return
    bad = [j for j in ids if not 0 <= int(j) < count]
    if bad:
        raise ValueError(f"{name} holds lane indices {bad} outside [0, {count})")


# ----------------------------------------------------------------------------- entry points


def build_paths_from_polylines(polylines: Sequence[np.ndarray],
                               successors: Sequence[Sequence[int]] | None,
                               start_candidates: Sequence[int] | None,
                               ego_pose: np.ndarray,
                               obstacles: np.ndarray | None, *,
                               scene_cfg: SceneConfig, planner_cfg: PlannerConfig,
                               route_lanes: Sequence[int] | None = None,
                               route_first: bool = False) -> ReferencePaths:
    """Reference paths from lane centre lines (module docstring for the method and cost).

    Args:
      polylines: L lane centre lines, each (N_i, 2+) x, y in metres, in driving direction.
      successors: L lists of successor lane indices; None infers them (polylines.geometric_successors).
      start_candidates: lanes the ego may start on (the route); None = every lane. When none
        of them is near the ego, every lane is tried before the straight fallback.
      ego_pose: (3,) x, y (m), yaw (rad) in the frame of the polylines.
      obstacles: (n, 2) x, y (m) of obstacles, or None.
      route_lanes: lanes preferred at forks (default: start_candidates).
      route_first: add the off-route term to the cost (needs route lanes; off by default,
        which reproduces the reference's paths).
    Returns: ReferencePaths with P = scene_cfg.num_paths, S = scene_cfg.path_samples, in the
      frame of the inputs. Raises ValueError naming the bad argument and its expected shape.
    """
    lines = check_polylines(polylines)
    ego = _check_array(ego_pose, "ego_pose", (3,))
    obstacles = (np.zeros((0, 2)) if obstacles is None
                 else _check_array(obstacles, "obstacles", (None, 2)))
    _check_successors(successors, len(lines))
    _check_lane_ids(start_candidates, len(lines), "start_candidates")
    _check_lane_ids(route_lanes, len(lines), "route_lanes")
    spacing = float(planner_cfg.path_spacing)
    if successors is None:
        successors = successors_of(lines)
    # Work around the ego (world coordinates can be large); shift back when packing.
    origin = ego[:2].copy()
    lines = [line - origin for line in lines]
    obstacles = obstacles - origin
    ego = np.array([0.0, 0.0, ego[2]])
    lengths = line_lengths(lines)
    usable = lengths >= MIN_LANE_LENGTH_M
    lanes = LaneCache(lines, spacing)
    everyone = range(len(lines))
    allowed = everyone if start_candidates is None else start_candidates
    starts = start_lanes(lanes, usable, allowed, ego, spacing)
    if not starts and start_candidates is not None:
        starts = start_lanes(lanes, usable, everyone, ego, spacing)
    route = set(int(j) for j in (route_lanes if route_lanes is not None
                                 else start_candidates or []))
    candidates = join_candidates(starts, lanes, lengths, successors, route, usable, ego,
                                 obstacles, spacing, route_first=route_first and bool(route))
    if not candidates:
        straight = straight_path(ego, spacing)
        candidates = [(straight_cost(straight, obstacles), straight)]
    kept = select_paths(candidates, scene_cfg.num_paths, spacing)
    return _pack([(cost, path + origin) for cost, path in kept], scene_cfg, spacing)


def _pack(kept: list[tuple[float, np.ndarray]], scene_cfg: SceneConfig,
          spacing: float) -> ReferencePaths:
    """Fixed arrays (P, S, 4) etc. from the kept (cost, path (M, 2)) pairs."""
    num, samples = scene_cfg.num_paths, scene_cfg.path_samples
    paths = np.zeros((num, samples, 4), np.float32)
    valid = np.zeros((num, samples), bool)
    cost = np.full((num,), np.inf, np.float32)
    length = np.zeros((num,), np.float32)
    for p, (path_cost, xy) in enumerate(kept):
        xy = xy[:samples]
        yaw, kappa = heading_and_curvature(xy, spacing)
        paths[p, : len(xy)] = np.concatenate([xy, yaw[:, None], kappa[:, None]], axis=1)
        valid[p, : len(xy)] = True
        cost[p] = path_cost
        length[p] = (len(xy) - 1) * spacing
    return ReferencePaths(paths=paths, valid=valid, cost=cost, length_m=length)


STATIC_OBSTACLE_SPEED = 0.5  # m/s


def build_reference_paths(scene, *, scene_cfg: SceneConfig,
                          planner_cfg: PlannerConfig) -> ReferencePaths:
    """Reference paths of one unbatched nuPlan Scene (ego frame, ego at the origin).

    Route lanes (scene.route_lanes with route_lanes_valid) are the start candidates and are
    preferred at forks; scene.lanes add connectivity beyond the route (copies of route lanes
    are dropped); successors are rebuilt geometrically. Obstacles are the valid agents that
    stand still at t = 0 (speed < STATIC_OBSTACLE_SPEED; moving traffic is the predictor's
    business, and the ScenarioNet converter uses the same rule).
    Returns ReferencePaths (P, S) per scene_cfg.
    """
    route = _valid_lines(scene.route_lanes, scene.route_lanes_valid)
    copies = _copies(scene.lanes, scene.lanes_valid, scene.route_lanes, scene.route_lanes_valid)
    lanes = _valid_lines(np.asarray(scene.lanes)[~copies], np.asarray(scene.lanes_valid)[~copies])
    present = np.asarray(scene.agents_past, np.float64)[:, -1]
    still = np.hypot(present[:, 3], present[:, 4]) < STATIC_OBSTACLE_SPEED
    obstacles = present[np.asarray(scene.agents_valid, bool) & still, :2]
    ego = np.asarray(scene.ego_past, np.float64)[-1, :3]
    route_ids = list(range(len(route)))
    return build_paths_from_polylines(route + lanes, None, route_ids, ego, obstacles,
                                      scene_cfg=scene_cfg, planner_cfg=planner_cfg)


def _valid_lines(points: np.ndarray, valid: np.ndarray) -> list[np.ndarray]:
    """The valid points (N_i, 2) of each padded polyline (R, Q, 2+), empty ones dropped."""
    points, valid = np.asarray(points, np.float64), np.asarray(valid, bool)
    lines = [points[i, valid[i], :2] for i in range(points.shape[0])]
    return [line for line in lines if len(line) >= 2]


def _copies(lanes, lanes_valid, route, route_valid, tol: float = 0.05) -> np.ndarray:
    """(L,) bool: lane l repeats some route lane point for point (within `tol` m)."""
    lanes, route = np.asarray(lanes)[..., :2], np.asarray(route)[..., :2]
    if lanes.shape[1] != route.shape[1]:
        return np.zeros(lanes.shape[0], bool)
    same_mask = np.all(np.asarray(lanes_valid)[:, None] == np.asarray(route_valid)[None], -1)
    close = np.all(np.abs(lanes[:, None] - route[None]) < tol, axis=(-2, -1))
    return np.any(same_mask & close & np.any(route_valid, -1)[None], axis=1)

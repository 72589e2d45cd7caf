"""The planner's Scene rebuilt from a SimScenario at one simulation step (pure JAX).

Called every step of the closed-loop `lax.scan`, vmapped over scenes; nothing here calls
`jax.jit` and nothing branches on traced values. The rules are those of
dtpp_jax.data.scenarionet.cut_sample, applied in the ego frame at step t (the simulated ego's
rear axle, x forward, y left):
- agents: the A nearest (box centre to rear axle) vehicles / pedestrians / cyclists present at
  t, nearest first; H-step histories where unobserved steps hold the nearest later observed
  state (masked in agents_past_valid); velocities rotated into the ego frame; yaw rate from
  one-sided differences between observed steps (backward, else forward; the host may also use
  t + 1, which a simulation cannot, so at t it is 0 without an observed t - 1).
- lanes: the L nearest lanes (minimum point distance) with a point within MAP_RADIUS_M, each
  cut to its run of points inside the radius around its nearest point and resampled to the
  scene's points by arc length; the traffic-light one-hot of step t on every point.
- route lanes: the same, among the lanes on the expert route; crosswalks: the C nearest
  outlines within the radius.
- paths: each world path re-cut at its sample nearest the ego (among samples heading within
  90 degrees of the ego, when any), the next S samples, masked past the path's end. In closed
  loop the search is confined to a window around the previous cut (`path_cut_index`), so a
  path that curls back or runs past itself can neither jump ahead nor back.
- speed limit: the lane under the ego's box centre (a point within ROUTE_MATCH_DISTANCE_M,
  heading within ROUTE_MATCH_HEADING_RAD; route lanes first), else the default.
Units: metres, seconds, m/s, radians.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dtpp_jax.config import PlannerConfig, SceneConfig
from dtpp_jax.data import scenario_format, scene_features
from dtpp_jax.geometry import (FAR_DISTANCE_M, FAR_SQUARED_DISTANCE_M2, points_to_frame,
                               vectors_to_frame, wrap_angle)
from dtpp_jax.scene import Scene
from dtpp_jax.sim.world import SimScenario

MAP_RADIUS_M = scene_features.MAP_RADIUS_M
MISALIGNED_PENALTY_M = 1e4  # path samples heading away from the ego lose to aligned ones
RUN_SPARE = 8  # extra lane candidates whose runs are checked (see _lane_rows)
CUT_BACK_SAMPLES = 50  # the re-cut may move back 5 m (the ego drifts back onto its path) ...
CUT_AHEAD_SAMPLES = 400  # ... and on 40 m per step (more than 0.1 s at any speed)


@struct.dataclass
class ObjectWindow:
    """Object states over the last W steps (t - W + 1 .. t), from the log or a simulation.

    Fields: states (N, W, 7) f32 world.OBJECT_COLUMNS (box centre x, y, heading, world
    vx, vy, length, width); valid (N, W) bool. W >= H; W = H + 1 gives every history step a
    backward yaw-rate difference.
    """

    states: Any
    valid: Any


def log_objects(world: SimScenario, step, *, scene_cfg: SceneConfig = SceneConfig()
                ) -> ObjectWindow:
    """Logged objects (non-reactive agents) over the H + 1 steps ending at `step`.

    step: () int, simulation step (0 = t0). Returns ObjectWindow with W = H + 1.
    """
    index, inside = _window(world, step, scene_cfg.history_steps + 1)
    return ObjectWindow(states=jnp.take(world.objects, index, axis=1),
                        valid=jnp.take(world.objects_valid, index, axis=1) & inside[None, :])


def log_ego_history(world: SimScenario, step, *, scene_cfg: SceneConfig = SceneConfig()):
    """(H, 7) logged ego history ending at `step` (world frame, world.EGO_LOG_COLUMNS), with
    unobserved steps holding the nearest later observed state (cut_sample's rule)."""
    index, inside = _window(world, step, scene_cfg.history_steps)
    observed = jnp.take(world.ego_valid, index) & inside
    return jnp.take(world.ego_log, index[_fill_later(observed)], axis=0)


def ego_history_row(x, y, heading, v, accel, yaw_rate):
    """One simulated ego step (...,) each -> (..., 7) EGO_LOG_COLUMNS: rear-axle x, y (m),
    heading (rad); body velocity (v, 0) m/s; body acceleration (accel, v * yaw_rate) m/s^2."""
    x, y, heading, v, accel, yaw_rate = jnp.broadcast_arrays(x, y, heading, v, accel, yaw_rate)
    return jnp.stack([x, y, heading, v, jnp.zeros_like(v), accel, v * yaw_rate], axis=-1)


def scene_at(world: SimScenario, step, ego_history, objects: ObjectWindow | None = None, *,
             scene_cfg: SceneConfig = SceneConfig(), planner_cfg: PlannerConfig = PlannerConfig(),
             rear_axle_offset_m: float = scenario_format.REAR_AXLE_OFFSET_M, path_cut=None) -> Scene:
    """The planner's Scene at simulation step `step` (module docstring for every rule).

    Args:
      world: one SimScenario (unbatched; vmap for batches).
      step: () int, simulation step (0 = t0); selects the traffic lights (and the log window
        when `objects` is None).
      ego_history: (H, 7) world.EGO_LOG_COLUMNS or (H, 5) [x, y, heading, v, a] of the rear
        axle in the world frame, oldest first, ending at `step` (see log_ego_history and
        ego_history_row).
      objects: the other objects' ObjectWindow ending at `step` (reactive agents); None
        replays the log (log_objects).
      path_cut: (P,) int32 world-path sample of each path's cut (`path_cut_index`); None
        searches the whole path.
    Returns: Scene in the ego frame at `step`, shapes from scene_cfg.
    """
    history = _ego_columns(ego_history, scene_cfg.history_steps)
    pose = history[-1, :3]
    if objects is None:
        objects = log_objects(world, step, scene_cfg=scene_cfg)
    agents_past, agents_past_valid, agents_valid = _agents(world, objects, pose, scene_cfg)
    time_index = jnp.clip(world.t0_index + step, 0, world.lane_lights.shape[1] - 1)
    lights = jnp.take(world.lane_lights, time_index, axis=1).astype(jnp.float32)  # (L, 4)
    nearest = _lane_nearest(world, pose)
    lanes, lanes_valid, rows, chosen = _lane_rows(
        world, pose, nearest, lights, world.lanes_valid[:, 0], scene_cfg.num_lanes,
        scene_cfg.lane_points)
    route, route_valid, _, _ = _lane_rows(
        world, pose, nearest, lights, world.lanes_valid[:, 0] & world.lane_on_route,
        scene_cfg.num_route_lanes, scene_cfg.route_points)
    crosswalks, crosswalks_valid = _crosswalks(world, pose, scene_cfg.num_crosswalks)
    if path_cut is None:
        path_cut = path_cut_index(world, pose)
    paths, paths_valid = _recut_paths(world, pose, path_cut, scene_cfg.path_samples)
    return Scene(
        ego_past=jnp.concatenate([points_to_frame(history[:, :2], pose),
                                  wrap_angle(history[:, 2:3] - pose[2]), history[:, 3:]], axis=-1),
        agents_past=agents_past, agents_past_valid=agents_past_valid, agents_valid=agents_valid,
        lanes=lanes, lanes_valid=lanes_valid, crosswalks=crosswalks,
        crosswalks_valid=crosswalks_valid, route_lanes=route[..., :3],
        route_lanes_valid=route_valid, paths=paths, paths_valid=paths_valid,
        speed_limit=_speed_limit(world, rows, chosen, pose, rear_axle_offset_m,
                                 planner_cfg.default_speed_limit))


# ------------------------------------------------------------------------------ helpers


def _window(world: SimScenario, step, length: int):
    """World step indices (length,) ending at `step` (clipped) and whether each is real."""
    index = world.t0_index + step - (length - 1) + jnp.arange(length)
    inside = (index >= 0) & (index < world.ego_valid.shape[0])
    return jnp.clip(index, 0, world.ego_valid.shape[0] - 1), inside


def _fill_later(observed):
    """(W,) bool -> (W,) int: index of the nearest observed step at or after each step (the
    last step when none is)."""
    last = observed.shape[0] - 1
    position = jnp.where(observed, jnp.arange(observed.shape[0]), last)
    return jax.lax.cummin(position, axis=0, reverse=True)


def _ego_columns(history, steps: int):
    """(H, 5) or (H, 7) ego history -> (H, 7) EGO_LOG_COLUMNS (static shape check)."""
    if history.ndim != 2 or history.shape[0] != steps or history.shape[1] not in (5, 7):
        raise ValueError(f"ego_history has shape {history.shape}, expected ({steps}, 7) "
                         f"[x, y, heading, vx, vy, ax, ay] or ({steps}, 5) [x, y, heading, v, a]")
    if history.shape[1] == 7:
        return history
    zero = jnp.zeros_like(history[:, :1])
    return jnp.concatenate([history[:, :4], zero, history[:, 4:5], zero], axis=-1)


def _squared_distance(xy, pose):
    return (xy[..., 0] - pose[0]) ** 2 + (xy[..., 1] - pose[1]) ** 2


def _nearest_k(distance, eligible, count: int):
    """Indices (count,) of the `count` smallest distances (n,) among eligible ones, nearest
    first (ties: lower index first), and whether each pick is eligible (count,)."""
    n = distance.shape[0]
    if n < count:  # static shapes: pad with ineligible entries
        pad = jnp.full((count - n,), FAR_SQUARED_DISTANCE_M2, distance.dtype)
        distance = jnp.concatenate([distance, pad])
        eligible = jnp.concatenate([eligible, jnp.zeros((count - n,), bool)])
    _, index = jax.lax.top_k(jnp.where(eligible, -distance, -jnp.inf), count)
    return jnp.minimum(index, n - 1), eligible[index]


# ------------------------------------------------------------------------------- agents


def _agents(world: SimScenario, objects: ObjectWindow, pose, cfg: SceneConfig):
    """(A, H, 11) AGENT_PAST_COLUMNS, (A, H) observed mask and (A,) validity."""
    steps = cfg.history_steps
    if objects.states.shape[1] < steps:
        raise ValueError(f"objects.states has shape {objects.states.shape}, expected "
                         f"(N, W >= {steps}, 7)")
    present = objects.valid[:, -1] & (jnp.sum(world.object_types, axis=-1) > 0)
    distance = _squared_distance(objects.states[:, -1, :2], pose)
    rows, chosen = _nearest_k(distance, present, cfg.num_agents)
    states = objects.states[rows]  # (A, W, 7)
    observed = objects.valid[rows] & chosen[:, None]
    yaw_rate = _observed_rate(states[..., 2], observed, cfg.dt)[:, -steps:]
    states, observed = states[:, -steps:], observed[:, -steps:]
    fill = jax.vmap(_fill_later)(observed)  # (A, H)
    states = jnp.take_along_axis(states, fill[..., None], axis=1)
    yaw_rate = jnp.take_along_axis(yaw_rate, fill, axis=1)
    types = jnp.broadcast_to(world.object_types[rows][:, None, :], states.shape[:2] + (3,))
    features = jnp.concatenate([
        points_to_frame(states[..., :2], pose), wrap_angle(states[..., 2:3] - pose[2]),
        vectors_to_frame(states[..., 3:5], pose[2]), yaw_rate[..., None], states[..., 5:7], types],
        axis=-1)
    return jnp.where(chosen[:, None, None], features, 0.0), observed, chosen


def _observed_rate(heading, observed, dt: float):
    """(A, W) yaw rate (rad/s): backward difference where the previous step is observed,
    else forward, else 0 (cut_sample's rule)."""
    pair = observed[:, 1:] & observed[:, :-1]
    rate = jnp.where(pair, wrap_angle(heading[:, 1:] - heading[:, :-1]) / dt, 0.0)
    zero = jnp.zeros_like(rate[:, :1])
    backward = jnp.concatenate([zero, rate], axis=1)
    forward = jnp.concatenate([rate, zero], axis=1)
    has_back = jnp.concatenate([jnp.zeros_like(pair[:, :1]), pair], axis=1)
    return jnp.where(has_back, backward, forward)


# -------------------------------------------------------------------------------- lanes


def _lane_nearest(world: SimScenario, pose):
    """(L,) squared distance (m^2) from the ego to each world lane's nearest valid point.

    The only pass over every lane point per step (the cost that scales with L x Q)."""
    return jnp.min(jnp.where(world.lanes_valid, _squared_distance(world.lanes[..., :2], pose),
                             FAR_SQUARED_DISTANCE_M2), axis=1)


def _lane_rows(world: SimScenario, pose, nearest, lights, eligible, count: int,
               num_points: int):
    """(count, num_points, 7) LANE_COLUMNS in the ego frame, (count, num_points) mask, and
    the picked world rows (count,) and their validity: the nearest eligible lanes with a run
    of >= 2 points inside the radius.

    Runs are found for the count + RUN_SPARE nearest lanes only (a lane whose run is a
    single point lies at the radius; more than RUN_SPARE of them is not expected)."""
    near = eligible & (nearest <= MAP_RADIUS_M ** 2)
    candidates, picked = _nearest_k(nearest, near, count + RUN_SPARE)
    start, stop = jax.vmap(_run_inside, in_axes=(0, 0, None))(
        world.lanes[candidates, :, :2], world.lanes_valid[candidates], pose)
    usable = picked & (stop - start >= 2)
    # Keep the first `count` usable candidates, in order (a stable top-k over their rank).
    order, chosen = _nearest_k(jnp.arange(count + RUN_SPARE, dtype=nearest.dtype), usable,
                               count)
    rows = candidates[order]
    points = points_to_frame(world.lanes[rows, :, :2], pose)  # (count, Q, 2)
    xy, heading = jax.vmap(_resample_run, in_axes=(0, 0, 0, None))(
        points, start[order], stop[order], num_points)
    light = jnp.broadcast_to(lights[rows][:, None, :], (count, num_points, 4))
    features = jnp.concatenate([xy, heading[..., None], light], axis=-1)
    valid = jnp.broadcast_to(chosen[:, None], (count, num_points))
    return jnp.where(valid[..., None], features, 0.0), valid, rows, chosen


def _run_inside(points, valid, pose):
    """The run [start, stop) of consecutive points (Q, 2) within MAP_RADIUS_M of the ego that
    holds the lane's nearest point."""
    distance = jnp.where(valid, _squared_distance(points, pose), FAR_SQUARED_DISTANCE_M2)
    centre = jnp.argmin(distance)
    outside = distance > MAP_RADIUS_M ** 2
    index = jnp.arange(distance.shape[0])
    start = jnp.max(jnp.where(outside & (index < centre), index, -1)) + 1
    stop = jnp.min(jnp.where(outside & (index > centre), index, distance.shape[0]))
    return start, stop


def _resample_run(points, start, stop, num_points: int):
    """Points [start, stop) of a polyline (Q, 2) -> (num_points, 2) evenly spaced by arc
    length (ends kept) and the heading (num_points,) of the segment under each sample."""
    segment = points[1:] - points[:-1]  # (Q - 1, 2)
    index = jnp.arange(segment.shape[0])
    length = jnp.where((index >= start) & (index < stop - 1),
                       jnp.sqrt(jnp.sum(segment ** 2, axis=-1)), 0.0)
    along = jnp.concatenate([jnp.zeros((1,), points.dtype), jnp.cumsum(length)])  # (Q,)
    targets = along[-1] * jnp.arange(num_points, dtype=points.dtype) / (num_points - 1)
    under = jnp.searchsorted(along, targets, side="right") - 1
    under = jnp.clip(jnp.clip(under, start, stop - 2), 0, segment.shape[0] - 1)
    fraction = jnp.clip((targets - along[under]) / jnp.maximum(length[under], 1e-9), 0.0, 1.0)
    xy = points[under] + fraction[:, None] * segment[under]
    return xy, jnp.arctan2(segment[under, 1], segment[under, 0])


def _crosswalks(world: SimScenario, pose, count: int):
    """(count, Qc, 3) nearest crosswalk outlines within the radius (ego frame) and mask."""
    distance = jnp.where(world.crosswalks_valid,
                         _squared_distance(world.crosswalks[..., :2], pose),
                         FAR_SQUARED_DISTANCE_M2)
    nearest = jnp.min(distance, axis=1)
    eligible = world.crosswalks_valid[:, 0] & (nearest <= MAP_RADIUS_M ** 2)
    rows, chosen = _nearest_k(nearest, eligible, count)
    outline = world.crosswalks[rows]
    features = jnp.concatenate([points_to_frame(outline[..., :2], pose),
                                wrap_angle(outline[..., 2:3] - pose[2])], axis=-1)
    valid = world.crosswalks_valid[rows] & chosen[:, None]
    return jnp.where(valid[..., None], features, 0.0), valid


# -------------------------------------------------------------------------------- paths


def path_cut_index(world: SimScenario, pose, previous=None):
    """(P,) int32 sample of each world path where the re-cut starts: the sample nearest the
    rear-axle pose (3,) among those heading within 90 degrees of it (when any), searched in
    [previous - CUT_BACK_SAMPLES, previous + CUT_AHEAD_SAMPLES] when `previous` (P,) int32
    (the last step's cut) is given, else over the whole path."""
    aligned = jnp.abs(wrap_angle(world.paths[..., 2] - pose[2])) <= 0.5 * jnp.pi
    cost = jnp.sqrt(_squared_distance(world.paths[..., :2], pose))
    eligible = world.paths_valid
    if previous is not None:
        index = jnp.arange(world.paths.shape[1])[None, :]
        eligible = eligible & (index >= previous[:, None] - CUT_BACK_SAMPLES) & (
            index <= previous[:, None] + CUT_AHEAD_SAMPLES)
    cost = jnp.where(eligible, cost + jnp.where(aligned, 0.0, MISALIGNED_PENALTY_M), FAR_DISTANCE_M)
    return jnp.argmin(cost, axis=1).astype(jnp.int32)


def _recut_paths(world: SimScenario, pose, first, samples: int):
    """(P, S, 4) PATH_COLUMNS in the ego frame from world-path sample `first` (P,) on, and
    (P, S) prefix mask (past the world path's end: invalid)."""
    total = world.paths.shape[1]
    index = first[:, None] + jnp.arange(samples)[None, :]  # (P, S)
    clipped = jnp.minimum(index, total - 1)
    rows = jnp.take_along_axis(world.paths, clipped[..., None], axis=1)
    valid = jnp.take_along_axis(world.paths_valid, clipped, axis=1) & (index < total)
    features = jnp.concatenate([points_to_frame(rows[..., :2], pose),
                                wrap_angle(rows[..., 2:3] - pose[2]), rows[..., 3:4]], axis=-1)
    return jnp.where(valid[..., None], features, 0.0), valid


def _speed_limit(world: SimScenario, rows, chosen, pose, rear_axle_offset_m: float,
                 default: float):
    """() m/s: the limit of the lane under the ego's box centre (route lanes first), looked
    for among the picked scene lanes `rows` (count,) / `chosen` (count,): a lane within
    ROUTE_MATCH_DISTANCE_M of the centre lies within ~3.5 m of the rear axle, so it is one
    of the nearest lanes."""
    centre = jnp.stack([pose[0] + rear_axle_offset_m * jnp.cos(pose[2]),
                        pose[1] + rear_axle_offset_m * jnp.sin(pose[2])])
    lanes = world.lanes[rows]  # (count, Q, 3)
    distance = jnp.sqrt(_squared_distance(lanes[..., :2], centre))
    turn = jnp.abs(wrap_angle(lanes[..., 2] - pose[2]))
    match = (world.lanes_valid[rows] & chosen[:, None]
             & (distance <= scene_features.ROUTE_MATCH_DISTANCE_M)
             & (turn <= scene_features.ROUTE_MATCH_HEADING_RAD))
    on_route = match & world.lane_on_route[rows][:, None]
    nearest = jnp.min(jnp.where(match, distance, FAR_DISTANCE_M), axis=1)  # (count,)
    nearest_route = jnp.min(jnp.where(on_route, distance, FAR_DISTANCE_M), axis=1)
    lane = rows[jnp.where(jnp.any(on_route), jnp.argmin(nearest_route), jnp.argmin(nearest))]
    known = jnp.any(match) & world.lane_speed_limit_valid[lane]
    return jnp.where(known, world.lane_speed_limit[lane], jnp.float32(default))

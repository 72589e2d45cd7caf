"""PDM-Closed-style planner (Dauner et al. 2023; NUPLAN_METRICS.md, last section).

1. Centreline: the scene path that follows the route lanes (idm.centreline).
2. Proposals: IDM along it at speed_fractions x the speed limit and lateral_offsets
   (3 x 5 = 15), against constant-velocity forecasts of the agents (idm.py).
3. Simulation: each proposal is tracked for score_steps steps (4 s) from the ego's current
   state by the closed-loop simulator's LQR tracker + kinematic bicycle.
4. Scoring with the simulator's metric functions (dtpp_jax.sim.metrics) on the simulated
   ego and the forecast agents: multipliers no_ego_at_fault_collisions,
   drivable_area_compliance, driving_direction_compliance; weighted (5, 5, 2) progress,
   time_to_collision_within_bound, ego_is_comfortable. Progress is PDM-Closed's own: the
   centreline station gained by the simulated rear axle, relative to the best proposal
   whose multipliers are all non-zero (each clamped below at min_progress).
5. The best proposal's IDM poses are returned (the simulator then tracks them).
The metrics' map is built from the scene lanes near the centreline (scene_metric_map).
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dtpp_jax.config import Config
from dtpp_jax.config_eval import BaselineConfig
from dtpp_jax.eval.baselines.idm import (AgentForecast, Centreline, IDMRollout, Proposal,
                                         centreline, ego_speed, forecast_agents, idm_rollout,
                                         start_on_path, target_speed_limit)
from dtpp_jax.eval.baselines.path_geometry import (coarse_samples, nearest_sample,
                                                   path_usable, project_on_path)
from dtpp_jax.geometry import FAR_DISTANCE_M, wrap_angle
from dtpp_jax.scene import Scene
from dtpp_jax.sim import bicycle, tracker
from dtpp_jax.sim.metrics import METRICS, MetricMap, Rollout

MULTIPLIERS = ("no_ego_at_fault_collisions", "drivable_area_compliance",
               "driving_direction_compliance")
WEIGHTED = ("time_to_collision_within_bound", "ego_is_comfortable")  # beside progress
_TL_KNOWN = slice(3, 6)  # green, yellow, red columns of scene.LANE_COLUMNS


@struct.dataclass
class PDMResult:
    """PDM-Closed output, N proposals. plan (80, 3); valid () bool (the centreline was
    usable); proposals (N, 80, 3) IDM poses; simulated (N, score_steps + 1, 6) tracked ego
    rows [x, y, yaw, v, accel, yaw_rate] at t = 0 .. 4 s; scores (N,) in [0, 1];
    metrics {name: (N,)} the metric values and 'progress' (m); best () int32;
    centreline () int32 index of the scene path followed."""

    plan: Any
    valid: Any
    proposals: Any
    simulated: Any
    scores: Any
    metrics: Any
    best: Any
    centreline: Any


def pdm_proposal_grid(scene: Scene, *, cfg: Config,
                      baseline: BaselineConfig = BaselineConfig()) -> Proposal:
    """All (offset, target speed) pairs, offsets outer: fields (N,) with N = offsets x speeds."""
    offsets = jnp.asarray(baseline.lateral_offsets, jnp.float32)
    speeds = jnp.asarray(baseline.speed_fractions, jnp.float32) * target_speed_limit(scene, cfg=cfg)
    grid_offsets, grid_speeds = jnp.meshgrid(offsets, speeds, indexing="ij")
    return Proposal(offset=grid_offsets.reshape(-1), target_speed=grid_speeds.reshape(-1))


def initial_ego_state(scene: Scene, *, cfg: Config,
                      baseline: BaselineConfig = BaselineConfig()) -> bicycle.EgoState:
    """The ego now (ego frame): speed, body acceleration ego_past[-1, ax] and the steering
    angle of the last step's heading change (0 below 1 m/s)."""
    vehicle = baseline.sim.vehicle
    speed = ego_speed(scene)
    yaw_rate = wrap_angle(scene.ego_past[-1, 2] - scene.ego_past[-2, 2]) / cfg.scene.dt
    moving = speed > 1.0
    curvature = jnp.where(moving, yaw_rate / jnp.where(moving, speed, 1.0), 0.0)
    steer = jnp.clip(jnp.arctan(vehicle.wheelbase * curvature), -vehicle.max_steer,
                     vehicle.max_steer)
    low, high = baseline.idm.accel_range
    accel = jnp.clip(scene.ego_past[-1, 5], low, high)
    return bicycle.initial_state(0.0, 0.0, 0.0, speed, accel, steer, cfg=vehicle)


def simulate_proposal(state: bicycle.EgoState, poses, *, dt: float,
                      baseline: BaselineConfig = BaselineConfig()):
    """Track proposal poses (T, 3) (t = dt .. T dt) for score_steps steps from `state`.

    Returns (score_steps + 1, 6) metric rows [x, y, yaw, v, accel, yaw_rate] at t = 0 ..
    score_steps dt (row 0 = `state`). Needs T >= score_steps + horizon + 1.
    """
    sim = baseline.sim
    window = sim.tracker.horizon_steps + 2
    reference = tracker.reference_from_plan(state, poses)  # (T + 1, 3), row 0 = now

    def step(current, k):
        ahead = jax.lax.dynamic_slice_in_dim(reference, k, window)
        following = tracker.track_step(current, ahead, dt, cfg=sim)
        return following, bicycle.metric_row(following)

    _, rows = jax.lax.scan(step, state, jnp.arange(baseline.score_steps))
    return jnp.concatenate([bicycle.metric_row(state)[None], rows], axis=0)


def scene_metric_map(scene: Scene, line: Centreline, *, cfg: Config,
                     baseline: BaselineConfig = BaselineConfig()) -> MetricMap:
    """The metrics' map: the metric_lanes scene lanes nearest the first metric_lookahead m
    of the centreline (where every scored pose lies), as strips of lane_half_width; lanes
    with an observed traffic light are intersection lanes; no drivable polygons."""
    _, samples, ahead = coarse_samples(line.path, line.valid, spacing=cfg.planner.path_spacing,
                                       length=baseline.metric_lookahead,
                                       stride=baseline.route_check_stride)
    points = scene.lanes[..., :2].reshape(-1, 2)
    nearest = nearest_sample(points, samples[:, :2], ahead)
    gap = jnp.linalg.norm(points - samples[nearest, :2], axis=-1)
    gap = jnp.where(scene.lanes_valid.reshape(-1), gap, FAR_DISTANCE_M)
    lane_gap = jnp.min(gap.reshape(scene.lanes.shape[:2]), axis=-1)
    count = min(baseline.metric_lanes, scene.lanes.shape[0])
    chosen = jax.lax.top_k(-lane_gap, count)[1]
    lanes, lanes_valid = scene.lanes[chosen], scene.lanes_valid[chosen]
    lit = jnp.any((lanes[..., _TL_KNOWN] > 0.5) & lanes_valid[..., None], axis=(1, 2))
    route, route_valid = centreline_strips(line, lanes.shape[1], spacing=cfg.planner.path_spacing,
                                           length=baseline.route_strip_length)
    lane_valid = jnp.concatenate([lanes_valid, route_valid])
    return MetricMap(
        lane_centerlines=jnp.concatenate([lanes[..., :2], route]),
        lane_half_widths=jnp.full(lane_valid.shape, baseline.lane_half_width, jnp.float32),
        lane_valid=lane_valid,
        lane_in_intersection=jnp.concatenate([lit, jnp.zeros(route.shape[:1], bool)]),
        drivable_polygons=jnp.zeros((1, 4, 2), jnp.float32),
        drivable_polygons_valid=jnp.zeros((1, 4), bool))


def centreline_strips(line: Centreline, points: int, *, spacing: float, length: float):
    """The first `length` m of the centreline as lanes of the metrics' map, every metre:
    (K, points, 2) ego-frame points and (K, points) validity, consecutive rows sharing their
    end point. The scene's lanes reach about 50 m ahead; at highway speed the 4 s proposals
    go 100 m and more along the route, which is drivable."""
    stride = max(round(1.0 / spacing), 1)
    count = -(-round(length) // (points - 1))
    index = (jnp.arange(count)[:, None] * (points - 1) + jnp.arange(points)[None]) * stride
    inside = index < line.path.shape[0]
    index = jnp.minimum(index, line.path.shape[0] - 1)
    return line.path[index, :2], line.valid[index] & inside


def forecast_objects(forecast: AgentForecast, steps: int):
    """The forecast agents as metric objects: (A, steps + 1, 7) sim.metrics OBJECT_COLUMNS
    [x, y, yaw, vx, vy, length, width] at t = 0 .. steps dt, and (A, steps + 1) validity."""
    boxes = forecast.boxes[: steps + 1].swapaxes(0, 1)  # (A, T, 5)
    velocity = jnp.broadcast_to(forecast.velocity[:, None, :], boxes.shape[:2] + (2,))
    objects = jnp.concatenate([boxes[..., :3], velocity, boxes[..., 3:]], axis=-1)
    return objects, jnp.broadcast_to(forecast.valid[:, None], boxes.shape[:2])


def proposal_rollout(ego_rows, forecast: AgentForecast, lane_map: MetricMap, line: Centreline,
                     scene: Scene, *, baseline: BaselineConfig = BaselineConfig()) -> Rollout:
    """sim.metrics Rollout of one simulated proposal (ego rows (T, 6), T = score_steps + 1).

    expert and route are the simulated ego and the centreline: the scorer computes progress
    itself (PDM-Closed's relative progress), so the metrics that read them are not called."""
    steps = ego_rows.shape[0] - 1
    objects, objects_valid = forecast_objects(forecast, steps)
    limit = jnp.full((steps + 1,), scene.speed_limit, jnp.float32)
    stride = baseline.route_check_stride
    return Rollout(ego=ego_rows, objects=objects, object_types=forecast.object_types,
                   objects_valid=objects_valid, expert=ego_rows[:, :3], speed_limit=limit,
                   speed_limit_valid=jnp.broadcast_to(scene.speed_limit > 0.0, (steps + 1,)),
                   route=line.path[::stride, :2], route_valid=line.valid[::stride],
                   map=lane_map)


def relative_progress(progress, eligible, *, floor: float):
    """PDM-Closed progress score (N,) from progress (N,) m and eligibility (N,) bool (all
    multipliers non-zero): max(p, floor) / max(best eligible, floor), capped at 1, 0 when
    p < -floor."""
    best = jnp.max(jnp.where(eligible, progress, 0.0))
    ratio = jnp.minimum(jnp.maximum(progress, floor) / jnp.maximum(best, floor), 1.0)
    return jnp.where(progress < -floor, 0.0, ratio)


def score_proposals(simulated, forecast: AgentForecast, line: Centreline, scene: Scene, *,
                    cfg: Config, baseline: BaselineConfig = BaselineConfig()):
    """Score N simulated proposals (N, T, 6) -> (scores (N,) in [0, 1], {metric: (N,)})."""
    lane_map = scene_metric_map(scene, line, cfg=cfg, baseline=baseline)

    def metric_values(ego_rows):
        rollout = proposal_rollout(ego_rows, forecast, lane_map, line, scene, baseline=baseline)
        return {name: METRICS[name](rollout, cfg=baseline.sim).value
                for name in MULTIPLIERS + WEIGHTED}

    values = jax.vmap(metric_values)(simulated)
    start, _ = start_on_path(line, cfg=cfg)
    station, _, _ = project_on_path(simulated[:, -1, :2], line.path, line.valid,
                                    spacing=cfg.planner.path_spacing)
    values["progress"] = station - start
    multiplier = 1.0
    for name in MULTIPLIERS:
        multiplier = multiplier * values[name]
    progress = relative_progress(values["progress"], multiplier > 0.0,
                                 floor=baseline.sim.metrics.min_progress)
    w_progress, w_ttc, w_comfort = baseline.score_weights
    weighted = (w_progress * progress + w_ttc * values[WEIGHTED[0]]
                + w_comfort * values[WEIGHTED[1]]) / (w_progress + w_ttc + w_comfort)
    return multiplier * weighted, values


def pdm_closed_plan(scene: Scene, *, cfg: Config,
                    baseline: BaselineConfig = BaselineConfig()) -> PDMResult:
    """PDM-Closed-style planner on one scene -> PDMResult (plan (80, 3) x, y, heading).

    The best proposal has the highest score; among equal scores a proposal without an
    at-fault collision wins, then the earliest (centreline, slowest first).
    """
    if cfg.scene.future_steps < baseline.score_steps + baseline.sim.tracker.horizon_steps + 1:
        raise ValueError(f"pdm_closed_plan: cfg.scene.future_steps={cfg.scene.future_steps} "
                         f"must be >= score_steps + tracker horizon + 1 = "
                         f"{baseline.score_steps + baseline.sim.tracker.horizon_steps + 1}")
    line = centreline(scene, cfg=cfg, baseline=baseline)
    forecast = forecast_agents(scene, line, cfg.scene.future_steps, cfg=cfg)
    grid = pdm_proposal_grid(scene, cfg=cfg, baseline=baseline)
    rollouts: IDMRollout = jax.vmap(lambda p: idm_rollout(scene, line, forecast, p, cfg=cfg,
                                                          baseline=baseline))(grid)
    state = initial_ego_state(scene, cfg=cfg, baseline=baseline)
    simulated = jax.vmap(lambda poses: simulate_proposal(state, poses, dt=cfg.scene.dt,
                                                         baseline=baseline))(rollouts.poses)
    scores, values = score_proposals(simulated, forecast, line, scene, cfg=cfg,
                                     baseline=baseline)
    # Scores lie in [0, 1]: the small bonus for no collision only breaks ties.
    safe = values["no_ego_at_fault_collisions"] > 0.0
    best = jnp.argmax(scores + 1e-3 * safe.astype(jnp.float32)).astype(jnp.int32)
    return PDMResult(plan=rollouts.poses[best], valid=path_usable(line.valid),
                     proposals=rollouts.poses, simulated=simulated, scores=scores,
                     metrics=values, best=best, centreline=line.index)

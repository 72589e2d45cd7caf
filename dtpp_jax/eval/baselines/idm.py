"""IDM along a centreline: agent forecasts, the leader search, the rollout and the IDM planner.

Ego frame (rear axle at the origin, heading 0). A proposal drives the centreline shifted
laterally by `offset` (m, + left); the shift is blended in from the ego's current lateral
offset over max(min_blend_length, blend_time * v0) metres with a smoothstep, so that no pose
jumps sideways. Agents are forecast at constant velocity from scene.agents_past[:, -1]
(vx, vy in the ego frame, heading held); only agents valid at t = 0 count. The ego follows IDM
(NUPLAN_METRICS.md constants: s0 1.0 m, T 1.5 s, a 1.0, b 2.0, delta 4) towards a target
speed; its leader is the nearest agent ahead whose centre lies within lane_half_width + half
its width of the (shifted) path, or a red light's stop line on the centreline (a stopped
obstacle of no length); the gap is bumper to bumper.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dtpp_jax.config import Config
from dtpp_jax.config_eval import BaselineConfig
from dtpp_jax.eval.baselines.path_geometry import (coarse_samples, lateral_profile, on_lanes,
                                                   path_pose, path_usable, project_on_path,
                                                   route_centreline)
from dtpp_jax.geometry import wrap_angle
from dtpp_jax.scene import Scene
from dtpp_jax.sim import geometry
from dtpp_jax.sim.idm import idm_acceleration

GREEN, RED = 3, 5  # tl_green, tl_red columns of scene.LANE_COLUMNS


@struct.dataclass
class Centreline:
    """The path the baselines follow: path (S, 4) [x, y, yaw, curvature] (ego frame, m /
    rad / 1/m) every cfg.planner.path_spacing m, valid (S,) prefix mask, index () int32 of
    the scene path it is, stop_station () m: its first red-light stop line ahead of the
    ego's front bumper (idm.no_leader_gap when there is none)."""

    path: Any
    valid: Any
    index: Any
    stop_station: Any


@struct.dataclass
class AgentForecast:
    """Constant-velocity agents at t = 0, dt, .., T dt (T + 1 times), A agents.

    boxes: (T + 1, A, 5) [x, y, yaw, length, width] centre boxes, m / rad;
    velocity: (A, 2) m/s (ego frame); valid: (A,) bool; object_types: (A,) int32
    (sim.metrics VEHICLE / PEDESTRIAN / BICYCLE, STATIC for an untyped agent);
    station, lateral: (T + 1, A) m along / left of the centreline (nearest sample);
    along_speed: (T + 1, A) m/s velocity component along the centreline.
    """

    boxes: Any
    velocity: Any
    valid: Any
    object_types: Any
    station: Any
    lateral: Any
    along_speed: Any


@struct.dataclass
class Proposal:
    """What one proposal drives: target lateral offset () m and target speed () m/s."""

    offset: Any
    target_speed: Any


@struct.dataclass
class IDMRollout:
    """One IDM rollout, T steps. poses (T, 3) x, y, heading (rear axle, t = dt .. T dt);
    station (T,) m along the centreline; speed (T,) m/s; accel (T,) m/s^2 (step t-1 -> t)."""

    poses: Any
    station: Any
    speed: Any
    accel: Any


def centreline(scene: Scene, *, cfg: Config,
               baseline: BaselineConfig = BaselineConfig()) -> Centreline:
    """The scene path that follows the route lanes (path_geometry.route_centreline) and its
    red-light stop line (red_light_station)."""
    path, valid, index = route_centreline(
        scene, spacing=cfg.planner.path_spacing, match_distance=baseline.route_match_distance,
        match_heading=baseline.route_match_heading, check_length=baseline.route_check_length,
        stride=baseline.route_check_stride, margin=baseline.route_margin)
    return Centreline(path=path, valid=valid, index=index,
                      stop_station=red_light_station(scene, path, valid, cfg=cfg,
                                                     baseline=baseline))


def red_light_station(scene: Scene, path, path_valid, *, cfg: Config,
                      baseline: BaselineConfig = BaselineConfig()):
    """() m: station on a path (S, 4) / (S,) where its first run of samples along red-lit
    scene lanes starts (one that the path follows for longer than any green-lit lane), among
    runs starting ahead of the ego's front bumper (a run the ego is already in does not stop
    it); idm.no_leader_gap when there is none. Samples are checked
    every route_check_stride over stop_line_lookahead m, so the line is found to within
    route_check_stride samples."""
    spacing = cfg.planner.path_spacing
    index, samples, checked = coarse_samples(path, path_valid, spacing=spacing,
                                             length=baseline.stop_line_lookahead,
                                             stride=baseline.route_check_stride)
    def along(column):
        lit = scene.lanes_valid & (scene.lanes[..., column] > 0.5)
        return on_lanes(samples, scene.lanes, lit, match_distance=baseline.route_match_distance,
                        match_heading=baseline.route_match_heading)

    red, green = along(RED) & checked, along(GREEN) & checked
    # A junction's connectors from one approach lane start together (straight on green, the
    # left turn beside it on red): a red run stops the path only where the path then follows
    # the red connector for longer than a green one.
    follows_red = _run_length(red) > _run_length(green)
    run_start = red & ~jnp.concatenate([jnp.zeros((1,), bool), red[:-1]]) & follows_red
    station = index.astype(jnp.float32) * spacing
    ego_station, _, _ = project_on_path(jnp.zeros((1, 2), jnp.float32), path, path_valid,
                                        spacing=spacing)
    vehicle = baseline.sim.vehicle
    front = ego_station[0] + vehicle.rear_axle_to_center + 0.5 * vehicle.length
    return jnp.min(jnp.where(run_start & (station > front), station,
                             jnp.float32(baseline.idm.no_leader_gap)))


def _run_length(flags):
    """(K,) int32: the number of consecutive True entries starting at each entry of (K,)."""
    def step(after, flag):
        here = jnp.where(flag, after + 1, 0)
        return here, here

    _, lengths = jax.lax.scan(step, jnp.int32(0), flags, reverse=True)
    return lengths


def forecast_agents(scene: Scene, line: Centreline, steps: int, *, cfg: Config
                    ) -> AgentForecast:
    """Constant-velocity forecast of every agent at t = 0 .. steps * dt (see AgentForecast)."""
    present = scene.agents_past[:, -1].astype(jnp.float32)
    valid = scene.agents_valid & scene.agents_past_valid[:, -1]
    times = jnp.arange(steps + 1, dtype=jnp.float32) * cfg.scene.dt
    velocity = present[:, 3:5]
    centres = present[None, :, :2] + times[:, None, None] * velocity[None, :, :]
    shape = centres.shape[:2]
    boxes = geometry.make_box(centres[..., 0], centres[..., 1],
                              jnp.broadcast_to(present[:, 2], shape),
                              jnp.broadcast_to(present[:, 6], shape),
                              jnp.broadcast_to(present[:, 7], shape))
    station, lateral, tangent = project_on_path(centres.reshape(-1, 2), line.path, line.valid,
                                                spacing=cfg.planner.path_spacing)
    along = jnp.sum(tangent.reshape(*shape, 2) * velocity[None, :, :], axis=-1)
    return AgentForecast(boxes=boxes, velocity=velocity, valid=valid,
                         object_types=agent_types(present[:, 8:11]),
                         station=station.reshape(shape), lateral=lateral.reshape(shape),
                         along_speed=along)


def agent_types(one_hot):
    """(A, 3) [is_vehicle, is_pedestrian, is_bicycle] -> (A,) int32 sim.metrics types
    (VEHICLE 0, PEDESTRIAN 1, BICYCLE 2; an agent with no type set is STATIC 3)."""
    typed = jnp.any(one_hot > 0.5, axis=-1)
    return jnp.where(typed, jnp.argmax(one_hot, axis=-1), 3).astype(jnp.int32)


def leader_gap(station, speed, lateral_target, forecast: AgentForecast, step, stop_station,
               *, baseline: BaselineConfig):
    """Bumper-to-bumper gap (m) and speed (m/s) of the ego's leader at forecast time `step`.

    station: () ego rear-axle station; speed: () ego speed; lateral_target: fn station -> ()
    lateral offset of the ego's path there; stop_station: () m, a stop line (speed 0).
    No leader: (idm.no_leader_gap, speed).
    """
    vehicle = baseline.sim.vehicle
    agent_station = forecast.station[step]
    width = forecast.boxes[step, :, 4]
    in_corridor = (jnp.abs(forecast.lateral[step] - lateral_target(agent_station))
                   < baseline.lane_half_width + 0.5 * width)
    ahead = agent_station > station + vehicle.rear_axle_to_center
    is_leader = forecast.valid & in_corridor & ahead
    front_bumper = station + vehicle.rear_axle_to_center + 0.5 * vehicle.length
    gap = jnp.where(is_leader, agent_station - 0.5 * forecast.boxes[step, :, 3] - front_bumper,
                    baseline.idm.no_leader_gap)
    nearest = jnp.argmin(gap)
    lead_speed = jnp.where(is_leader[nearest], forecast.along_speed[step, nearest], speed)
    stop_gap = stop_station - front_bumper
    stops = stop_gap < gap[nearest]
    return jnp.where(stops, stop_gap, gap[nearest]), jnp.where(stops, 0.0, lead_speed)


def start_on_path(line: Centreline, *, cfg: Config):
    """Ego station (m) and lateral offset (m) of the rear axle (the origin) on the centreline."""
    station, lateral, _ = project_on_path(jnp.zeros((1, 2), jnp.float32), line.path, line.valid,
                                          spacing=cfg.planner.path_spacing)
    return station[0], lateral[0]


def ego_speed(scene: Scene):
    """Current ego speed (m/s): norm of ego_past[-1, vx, vy]."""
    return jnp.hypot(scene.ego_past[-1, 3], scene.ego_past[-1, 4])


def target_speed_limit(scene: Scene, *, cfg: Config):
    """scene.speed_limit (m/s), or the planner default where it is not positive."""
    return jnp.where(scene.speed_limit > 0.0, scene.speed_limit, cfg.planner.default_speed_limit)


def idm_rollout(scene: Scene, line: Centreline, forecast: AgentForecast, proposal: Proposal, *,
                cfg: Config, baseline: BaselineConfig = BaselineConfig()) -> IDMRollout:
    """Drive IDM along the centreline shifted by proposal.offset for cfg.scene.future_steps.

    forecast: forecast_agents(scene, line, future_steps) (shared by all proposals of a scene).
    Returns IDMRollout (poses (80, 3) at t = 0.1 .. 8.0 s).
    """
    dt = cfg.scene.dt
    start_station, start_lateral = start_on_path(line, cfg=cfg)
    v0 = ego_speed(scene)
    blend = jnp.maximum(baseline.min_blend_length, baseline.blend_time * v0)

    def lateral_at(station):
        return lateral_profile(station, start_station, start_lateral, proposal.offset, blend)[0]

    def step(carry, k):
        station, speed = carry
        gap, lead_speed = leader_gap(station, speed, lateral_at, forecast, k, line.stop_station,
                                     baseline=baseline)
        accel = idm_acceleration(speed, proposal.target_speed, gap, lead_speed, 0.0,
                                 cfg=baseline.idm)
        new_speed = jnp.maximum(speed + accel * dt, 0.0)
        new_station = station + 0.5 * (speed + new_speed) * dt
        return (new_station, new_speed), (new_station, new_speed, (new_speed - speed) / dt)

    _, (station, speed, accel) = jax.lax.scan(step, (start_station, v0),
                                              jnp.arange(cfg.scene.future_steps))
    poses = offset_poses(line, station, start_station, start_lateral, proposal.offset, blend,
                         cfg=cfg)
    return IDMRollout(poses=poses, station=station, speed=speed, accel=accel)


def offset_poses(line: Centreline, station, start_station, start_lateral, offset, blend, *,
                 cfg: Config):
    """Poses (T, 3) at stations (T,) m of the centreline shifted by the blended offset."""
    centre = jax.vmap(lambda s: path_pose(line.path, line.valid, s,
                                          spacing=cfg.planner.path_spacing))(station)
    lateral, slope = lateral_profile(station, start_station, start_lateral, offset, blend)
    normal = geometry.heading_vector(centre[:, 2] + 0.5 * jnp.pi)
    xy = centre[:, :2] + lateral[:, None] * normal
    yaw = wrap_angle(centre[:, 2] + jnp.arctan(slope))
    return jnp.concatenate([xy, yaw[:, None]], axis=-1)


def idm_plan(scene: Scene, *, cfg: Config, baseline: BaselineConfig = BaselineConfig()):
    """IDM planner: (plan (80, 3) x, y, heading, valid () bool = the centreline is usable).

    Target speed = the speed limit along the route centreline, no lateral offset (the ego
    blends onto it).
    """
    line = centreline(scene, cfg=cfg, baseline=baseline)
    forecast = forecast_agents(scene, line, cfg.scene.future_steps, cfg=cfg)
    proposal = Proposal(offset=jnp.float32(0.0), target_speed=target_speed_limit(scene, cfg=cfg))
    rollout = idm_rollout(scene, line, forecast, proposal, cfg=cfg, baseline=baseline)
    return rollout.poses, path_usable(line.valid)

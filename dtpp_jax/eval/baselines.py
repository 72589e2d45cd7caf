"""Rule-based baseline planners: IDM along a reference path and a PDM-Closed-style planner.

Both work on one Scene in the ego frame (rear axle at the origin, heading 0), are pure JAX
with fixed shapes (vmap over scenes, jit by the caller) and return 80 poses (x, y, heading)
of the rear axle at t = 0.1 .. 8.0 s.

Shared pieces (documented where they are defined):
- the reference path is scene.paths[0]; sample k lies at arc length k * path_spacing and a
  pose at any arc length is linearly interpolated (straight extrapolation past the ends);
- a proposal drives the path shifted laterally by `offset` (m, + left); the shift is blended
  in from the ego's current lateral offset over `max(min_blend_length, blend_time * v0)`
  metres with a smoothstep, so that no pose jumps sideways;
- agents are forecast at constant velocity from scene.agents_past[:, -1] (vx, vy taken in
  the ego frame, heading held); only agents valid at t = 0 count;
- the ego follows IDM (NUPLAN_METRICS.md constants: s0 1.0 m, T 1.5 s, a 1.0, b 2.0,
  delta 4) towards a target speed; its leader is the nearest agent ahead whose centre lies
  within lane_half_width + half its width of the (shifted) path; the gap is bumper to bumper.
PDM-Closed (NUPLAN_METRICS.md, last section): 15 IDM proposals (3 offsets x 5 target speeds)
scored over the first 4 s with a simplified nuPlan closed-loop score; the best one is kept.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dtpp_jax.config import Config
from dtpp_jax.scene import Scene
from dtpp_jax.sim import geometry
from dtpp_jax.sim.bicycle import rear_axle_to_center_box
from dtpp_jax.sim.idm import idm_acceleration
from dtpp_jax.sim.sim_config import IDMConfig, MetricsConfig, VehicleConfig

# Coarse step (samples) of the nearest-sample searches along a reference path.
PROJECTION_STRIDE = 10


@dataclasses.dataclass(frozen=True, kw_only=True)
class BaselineConfig:
    """Knobs of the IDM and PDM-Closed baselines (metres, seconds, m/s)."""

    # nuPlan's IDM constants; the ego may brake up to 5 m/s^2 (PlannerConfig.accel_range),
    # harder than the reactive agents' -2 clip, so that it can stop for what it sees late.
    idm: IDMConfig = IDMConfig(accel_range=(-5.0, 1.0))
    vehicle: VehicleConfig = VehicleConfig()
    metrics: MetricsConfig = MetricsConfig()
    lane_half_width: float = 1.75  # leader corridor and drivable-area tolerance
    # Offsets (m, + left): the centreline first so that ties keep the lane.
    lateral_offsets: tuple[float, ...] = (0.0, -1.0, 1.0)
    speed_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)  # x speed limit
    blend_time: float = 3.0  # s of the current speed over which an offset is blended in
    min_blend_length: float = 10.0  # m
    score_steps: int = 40  # 4 s at 0.1 s
    ttc_steps: int = 9  # projections at 0.1 .. 0.9 s (below the 0.95 s bound)
    # Drivable area: the lanes nearest to this much of the path are checked (4 s at 15 m/s
    # is 60 m; more lanes than this close to the path is unusual outside big junctions).
    drivable_lanes: int = 12
    drivable_lookahead: float = 80.0  # m
    # Weights of progress, time to collision and comfort (nuPlan: 5, 5, 2).
    score_weights: tuple[float, float, float] = (5.0, 5.0, 2.0)


@struct.dataclass
class AgentForecast:
    """Constant-velocity agents at t = 0, dt, .., T dt (T + 1 times), A agents.

    boxes: (T + 1, A, 5) [x, y, yaw, length, width] centre boxes, m / rad;
    velocity: (A, 2) m/s (ego frame); valid: (A,) bool;
    station, lateral: (T + 1, A) m along / left of the reference path (nearest sample);
    along_speed: (T + 1, A) m/s velocity component along the path.
    """

    boxes: Any
    velocity: Any
    valid: Any
    station: Any
    lateral: Any
    along_speed: Any


@struct.dataclass
class LaneSegments:
    """Lane centreline segments, G of them: start (G, 2) m, delta (G, 2) m (end - start),
    length_sq (G,) m^2 (floored at 1e-12), valid (G,) bool (both end points valid)."""

    start: Any
    delta: Any
    length_sq: Any
    valid: Any


@struct.dataclass
class Proposal:
    """What one proposal drives: target lateral offset () m and target speed () m/s."""

    offset: Any
    target_speed: Any


@struct.dataclass
class Rollout:
    """One IDM rollout, T steps. poses (T, 3) x, y, heading (rear axle, t = dt .. T dt);
    station (T,) m along the reference path; speed (T,) m/s; accel (T,) m/s^2 (step t-1 -> t)."""

    poses: Any
    station: Any
    speed: Any
    accel: Any


@struct.dataclass
class PDMResult:
    """PDM-Closed output, N proposals. plan (80, 3); valid () bool (the path was usable);
    proposals (N, 80, 3); scores (N,) in [0, 1]; at_fault_collision (N,) bool;
    drivable (N,) bool; best () int32 index of the chosen proposal."""

    plan: Any
    valid: Any
    proposals: Any
    scores: Any
    at_fault_collision: Any
    drivable: Any
    best: Any


# ----------------------------------------------------------------------------- path lookups

def path_usable(path_valid):
    """(S,) bool prefix mask -> () bool: at least one segment to follow."""
    return path_valid[0] & path_valid[1]


def path_pose(path, path_valid, station, *, spacing: float):
    """Interpolated pose on a path at arc length `station`.

    path: (S, 4) [x, y, yaw, curvature], sample k at k * spacing m; path_valid: (S,) prefix;
    station: () m (straight extrapolation before the start and past the last valid sample).
    Returns (3,) [x, y, yaw] (m, rad).
    """
    last_segment = jnp.maximum(jnp.sum(path_valid) - 2, 0)
    position = station / spacing
    start = jnp.clip(jnp.floor(position).astype(jnp.int32), 0, last_segment)
    fraction = position - start
    here, after = path[start], path[start + 1]
    xy = here[:2] + fraction * (after[:2] - here[:2])
    turn = geometry.wrap_angle(after[2] - here[2])
    yaw = geometry.wrap_angle(here[2] + jnp.clip(fraction, 0.0, 1.0) * turn)
    return jnp.concatenate([xy, yaw[None]])


def project_on_path(points, path, path_valid, *, spacing: float):
    """Station and lateral offset of points w.r.t. a path (nearest valid sample, refined
    along its tangent).

    points: (N, 2) m; path (S, 4); path_valid (S,). Returns station (N,) m, lateral (N,) m
    (+ left) and tangent (N, 2) unit vectors of the nearest samples.
    The nearest sample is searched coarse to fine (every PROJECTION_STRIDE-th sample, then
    the samples around the coarse winner): exact for paths that do not double back within
    PROJECTION_STRIDE samples.
    """
    num_samples = path.shape[0]
    coarse = jnp.arange(0, num_samples, PROJECTION_STRIDE)
    near_coarse = coarse[_nearest_sample(points, path[coarse, :2], path_valid[coarse])]
    window = jnp.arange(-PROJECTION_STRIDE, PROJECTION_STRIDE + 1)
    candidates = jnp.clip(near_coarse[:, None] + window[None, :], 0, num_samples - 1)  # (N, W)
    distance_sq = jnp.where(path_valid[candidates],
                            _squared_distances(points, path[candidates, 0], path[candidates, 1]),
                            geometry.FAR)
    nearest = jnp.take_along_axis(candidates, jnp.argmin(distance_sq, axis=-1)[:, None], axis=1)[:, 0]
    tangent = geometry.heading_vector(path[nearest, 2])
    offset = points - path[nearest, :2]
    station = nearest * spacing + jnp.sum(offset * tangent, axis=-1)
    lateral = tangent[:, 0] * offset[:, 1] - tangent[:, 1] * offset[:, 0]
    return station, lateral, tangent


def _nearest_sample(points, samples, samples_valid):
    """Index (N,) of the nearest valid sample (K, 2) to each point (N, 2)."""
    shape = (points.shape[0], samples.shape[0])
    distance_sq = _squared_distances(points, jnp.broadcast_to(samples[None, :, 0], shape),
                                     jnp.broadcast_to(samples[None, :, 1], shape))
    return jnp.argmin(jnp.where(samples_valid[None, :], distance_sq, geometry.FAR), axis=-1)


def _squared_distances(points, x, y):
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


# ----------------------------------------------------------------------------- agents

def forecast_agents(scene: Scene, steps: int, *, cfg: Config) -> AgentForecast:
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
    station, lateral, tangent = project_on_path(
        centres.reshape(-1, 2), scene.paths[0], scene.paths_valid[0],
        spacing=cfg.planner.path_spacing)
    along = jnp.sum(tangent.reshape(*shape, 2) * velocity[None, :, :], axis=-1)
    return AgentForecast(boxes=boxes, velocity=velocity, valid=valid,
                         station=station.reshape(shape), lateral=lateral.reshape(shape),
                         along_speed=along)


def leader_gap(station, speed, lateral_target, forecast: AgentForecast, step, *,
               baseline: BaselineConfig):
    """Bumper-to-bumper gap (m) and speed (m/s) of the ego's leader at forecast time `step`.

    station: () ego rear-axle station; speed: () ego speed; lateral_target: fn station -> ()
    lateral offset of the ego's path there. No leader: (idm.no_leader_gap, speed).
    """
    vehicle = baseline.vehicle
    agent_station = forecast.station[step]
    length, width = forecast.boxes[step, :, 3], forecast.boxes[step, :, 4]
    ego_lateral_there = lateral_target(agent_station)
    in_corridor = (jnp.abs(forecast.lateral[step] - ego_lateral_there)
                   < baseline.lane_half_width + 0.5 * width)
    ahead = agent_station > station + vehicle.rear_axle_to_center
    is_leader = forecast.valid & in_corridor & ahead
    front_bumper = station + vehicle.rear_axle_to_center + 0.5 * vehicle.length
    gap = jnp.where(is_leader, agent_station - 0.5 * length - front_bumper,
                    baseline.idm.no_leader_gap)
    nearest = jnp.argmin(gap)
    has_leader = is_leader[nearest]
    return gap[nearest], jnp.where(has_leader, forecast.along_speed[step, nearest], speed)


# ----------------------------------------------------------------------------- IDM rollout

def start_on_path(scene: Scene, *, cfg: Config):
    """Ego station (m) and lateral offset (m) of the rear axle w.r.t. scene.paths[0]."""
    station, lateral, _ = project_on_path(jnp.zeros((1, 2), jnp.float32), scene.paths[0],
                                          scene.paths_valid[0], spacing=cfg.planner.path_spacing)
    return station[0], lateral[0]


def ego_speed(scene: Scene):
    """Current ego speed (m/s): norm of ego_past[-1, vx, vy]."""
    return jnp.hypot(scene.ego_past[-1, 3], scene.ego_past[-1, 4])


def target_speed_limit(scene: Scene, *, cfg: Config):
    """scene.speed_limit (m/s), or the planner default where it is not positive."""
    return jnp.where(scene.speed_limit > 0.0, scene.speed_limit, cfg.planner.default_speed_limit)


def idm_rollout(scene: Scene, forecast: AgentForecast, proposal: Proposal, *, cfg: Config,
                baseline: BaselineConfig = BaselineConfig()) -> Rollout:
    """Drive IDM along scene.paths[0] shifted by proposal.offset for cfg.scene.future_steps.

    forecast: forecast_agents(scene, future_steps) (shared by all proposals of a scene).
    Returns Rollout (poses (80, 3) at t = 0.1 .. 8.0 s).
    """
    dt, spacing = cfg.scene.dt, cfg.planner.path_spacing
    path, path_valid = scene.paths[0], scene.paths_valid[0]
    start_station, start_lateral = start_on_path(scene, cfg=cfg)
    v0 = ego_speed(scene)
    blend = jnp.maximum(baseline.min_blend_length, baseline.blend_time * v0)

    def lateral_at(station):
        return lateral_profile(station, start_station, start_lateral, proposal.offset, blend)[0]

    def step(carry, k):
        station, speed = carry
        gap, lead_speed = leader_gap(station, speed, lateral_at, forecast, k, baseline=baseline)
        accel = idm_acceleration(speed, proposal.target_speed, gap, lead_speed, 0.0,
                                 cfg=baseline.idm)
        new_speed = jnp.maximum(speed + accel * dt, 0.0)
        new_station = station + 0.5 * (speed + new_speed) * dt
        return (new_station, new_speed), (new_station, new_speed, (new_speed - speed) / dt)

    steps = jnp.arange(cfg.scene.future_steps)
    _, (station, speed, accel) = jax.lax.scan(step, (start_station, v0), steps)
    centre = jax.vmap(lambda s: path_pose(path, path_valid, s, spacing=spacing))(station)
    lateral, slope = lateral_profile(station, start_station, start_lateral, proposal.offset,
                                     blend)
    normal = geometry.heading_vector(centre[:, 2] + 0.5 * jnp.pi)
    xy = centre[:, :2] + lateral[:, None] * normal
    yaw = geometry.wrap_angle(centre[:, 2] + jnp.arctan(slope))
    poses = jnp.concatenate([xy, yaw[:, None]], axis=-1)
    return Rollout(poses=poses, station=station, speed=speed, accel=accel)


def idm_plan(scene: Scene, *, cfg: Config, baseline: BaselineConfig = BaselineConfig()):
    """IDM planner: (plan (80, 3) x, y, heading, valid () bool = scene.paths[0] usable).

    Target speed = the speed limit, no lateral offset (the ego blends onto the path).
    """
    forecast = forecast_agents(scene, cfg.scene.future_steps, cfg=cfg)
    proposal = Proposal(offset=jnp.float32(0.0), target_speed=target_speed_limit(scene, cfg=cfg))
    rollout = idm_rollout(scene, forecast, proposal, cfg=cfg, baseline=baseline)
    return rollout.poses, path_usable(scene.paths_valid[0])


# ----------------------------------------------------------------------------- PDM-Closed

def pdm_proposal_grid(scene: Scene, *, cfg: Config,
                      baseline: BaselineConfig = BaselineConfig()) -> Proposal:
    """All (offset, target speed) pairs, offsets outer: fields (N,) with N = offsets x speeds."""
    offsets = jnp.asarray(baseline.lateral_offsets, jnp.float32)
    speeds = jnp.asarray(baseline.speed_fractions, jnp.float32) * target_speed_limit(scene, cfg=cfg)
    grid_offsets, grid_speeds = jnp.meshgrid(offsets, speeds, indexing="ij")
    return Proposal(offset=grid_offsets.reshape(-1), target_speed=grid_speeds.reshape(-1))


def at_fault_collision(ego_boxes, speed, forecast: AgentForecast, *,
                       baseline: BaselineConfig = BaselineConfig()):
    """Simplified at-fault collision over T scored steps -> () bool.

    ego_boxes: (T, 5) centre boxes; speed: (T,) m/s; forecast boxes at the same times are
    forecast.boxes[1:T + 1]. Not at fault: ego (nearly) stopped or the agent behind it
    (angle from the ego heading > metrics.rear_angle_deg).
    """
    metrics = baseline.metrics
    agents = forecast.boxes[1:ego_boxes.shape[0] + 1]
    overlap = jax.vmap(lambda ego, others: jax.vmap(
        lambda other: geometry.boxes_overlap(ego, other))(others))(ego_boxes, agents)
    to_agent = agents[..., :2] - ego_boxes[:, None, :2]
    angle = jax.vmap(jax.vmap(geometry.angle_between, in_axes=(None, 0)))(ego_boxes[:, 2],
                                                                         to_agent)
    from_behind = angle > jnp.deg2rad(metrics.rear_angle_deg)
    moving = speed > metrics.stopped_speed
    return jnp.any(overlap & forecast.valid[None, :] & moving[:, None] & ~from_behind)


def nearby_lane_segments(scene: Scene, *, cfg: Config,
                         baseline: BaselineConfig = BaselineConfig()) -> LaneSegments:
    """The baseline.drivable_lanes lanes of scene.lanes nearest to the first
    baseline.drivable_lookahead m of scene.paths[0] (where every scored ego pose lies), as
    segments (see LaneSegments); shared by all proposals of a scene."""
    path, path_valid = scene.paths[0], scene.paths_valid[0]
    stride = PROJECTION_STRIDE
    ahead = jnp.arange(0, path.shape[0], stride)
    ahead_valid = path_valid[ahead] & (ahead * cfg.planner.path_spacing
                                       <= baseline.drivable_lookahead)
    lane_points = scene.lanes[..., :2].reshape(-1, 2)
    nearest = _nearest_sample(lane_points, path[ahead, :2], ahead_valid)
    gap = jnp.linalg.norm(lane_points - path[ahead[nearest], :2], axis=-1)
    gap = jnp.where(scene.lanes_valid.reshape(-1), gap, geometry.FAR)
    lane_gap = jnp.min(gap.reshape(scene.lanes.shape[:2]), axis=-1)
    num_lanes = min(baseline.drivable_lanes, scene.lanes.shape[0])
    chosen = jax.lax.top_k(-lane_gap, num_lanes)[1]
    lanes, valid = scene.lanes[chosen, :, :2], scene.lanes_valid[chosen]
    delta = lanes[:, 1:] - lanes[:, :-1]
    return LaneSegments(start=lanes[:, :-1].reshape(-1, 2), delta=delta.reshape(-1, 2),
                        length_sq=jnp.maximum(jnp.sum(delta * delta, axis=-1), 1e-12).reshape(-1),
                        valid=(valid[:, :-1] & valid[:, 1:]).reshape(-1))


def drivable(ego_boxes, segments: LaneSegments, *, baseline: BaselineConfig = BaselineConfig()):
    """Every corner of every ego box (T, 5) within lane_half_width + drivable_margin of a
    valid lane centreline segment -> () bool (True when there is no valid segment)."""
    corners = jax.vmap(geometry.box_corners)(ego_boxes).reshape(-1, 2)
    # x and y kept apart: (4T, G) planes vectorise far better than a trailing axis of 2.
    rel_x = corners[:, 0, None] - segments.start[None, :, 0]
    rel_y = corners[:, 1, None] - segments.start[None, :, 1]
    along = rel_x * segments.delta[None, :, 0] + rel_y * segments.delta[None, :, 1]
    t = jnp.clip(along / segments.length_sq[None, :], 0.0, 1.0)
    # |rel - t d|^2 without materialising the foot points.
    distance_sq = (rel_x * rel_x + rel_y * rel_y - 2.0 * t * along
                   + t * t * segments.length_sq[None, :])
    nearest_sq = jnp.min(jnp.where(segments.valid[None, :], distance_sq, geometry.FAR), axis=-1)
    reach = baseline.lane_half_width + baseline.metrics.drivable_margin
    return jnp.all(nearest_sq <= reach * reach) | ~jnp.any(segments.valid)


def ttc_within_bound(ego_boxes, speed, forecast: AgentForecast, *, cfg: Config,
                     baseline: BaselineConfig = BaselineConfig()):
    """No relevant agent met within the TTC bound -> () bool.

    ego_boxes (T, 5), speed (T,) m/s: the ego and the agents (forecast.boxes[1:T + 1]) are
    projected at constant velocity for 1 .. ttc_steps steps of dt; relevant agents lie ahead
    within metrics.ttc_ahead_deg of the ego heading; an ego below ttc_stopped_speed is safe.
    """
    metrics = baseline.metrics
    agents = forecast.boxes[1:ego_boxes.shape[0] + 1]
    horizons = jnp.arange(1, baseline.ttc_steps + 1, dtype=jnp.float32) * cfg.scene.dt
    ego_velocity = speed[:, None] * geometry.heading_vector(ego_boxes[:, 2])

    def meets(ego, velocity, agent, agent_velocity):
        # Translating boxes keep their separating axes: project gap and velocity once.
        axes, reach = geometry.separating_axes(ego, agent)
        gap = axes[:, 0] * (agent[0] - ego[0]) + axes[:, 1] * (agent[1] - ego[1])
        closing = (axes[:, 0] * (agent_velocity[0] - velocity[0])
                   + axes[:, 1] * (agent_velocity[1] - velocity[1]))
        moved = gap[None, :] + horizons[:, None] * closing[None, :]
        return jnp.any(jnp.all(jnp.abs(moved) <= reach[None, :], axis=-1))

    per_agent = jax.vmap(meets, in_axes=(None, None, 0, 0))
    hits = jax.vmap(per_agent, in_axes=(0, 0, 0, None))(ego_boxes, ego_velocity, agents,
                                                          forecast.velocity)
    to_agent = agents[..., :2] - ego_boxes[:, None, :2]
    angle = jax.vmap(jax.vmap(geometry.angle_between, in_axes=(None, 0)))(ego_boxes[:, 2],
                                                                         to_agent)
    relevant = (angle < jnp.deg2rad(metrics.ttc_ahead_deg)) & forecast.valid[None, :]
    moving = speed > metrics.ttc_stopped_speed
    return ~jnp.any(hits & relevant & moving[:, None])


def comfortable(accel, *, dt: float, baseline: BaselineConfig = BaselineConfig()):
    """Longitudinal acceleration (T,) m/s^2 within nuPlan's bounds and |jerk| below its
    bound (jerk = finite difference over dt) -> () bool."""
    m = baseline.metrics
    jerk = jnp.diff(accel) / dt
    return (jnp.all((accel > m.min_lon_accel) & (accel < m.max_lon_accel))
            & jnp.all(jnp.abs(jerk) < m.max_abs_jerk))


def progress_scores(progress, eligible, *, baseline: BaselineConfig = BaselineConfig()):
    """nuPlan progress ratio against the best eligible proposal.

    progress: (N,) m along the path over the scored horizon; eligible: (N,) bool (no collision,
    drivable). ratio = max(p, 2) / max(best, 2), capped at 1, 0 when p < -2 m. Returns (N,).
    """
    floor = baseline.metrics.min_progress
    best = jnp.max(jnp.where(eligible, progress, 0.0))
    ratio = jnp.minimum(jnp.maximum(progress, floor) / jnp.maximum(best, floor), 1.0)
    return jnp.where(progress < -floor, 0.0, ratio)


def score_rollouts(scene: Scene, rollouts: Rollout, forecast: AgentForecast, *, cfg: Config,
                   baseline: BaselineConfig = BaselineConfig()):
    """Simplified nuPlan score of N rollouts over the first score_steps steps.

    rollouts: Rollout with fields (N, T, ...). Returns dict of (N,) arrays: score in [0, 1],
    at_fault_collision, drivable, progress (m), ttc_ok, comfortable.
    """
    steps = baseline.score_steps
    boxes = rear_axle_to_center_box(rollouts.poses[:, :steps], cfg=baseline.vehicle)
    speed = rollouts.speed[:, :steps]
    start_station, _ = start_on_path(scene, cfg=cfg)
    collision = jax.vmap(lambda b, v: at_fault_collision(b, v, forecast, baseline=baseline))(
        boxes, speed)
    segments = nearby_lane_segments(scene, cfg=cfg, baseline=baseline)
    on_road = jax.vmap(lambda b: drivable(b, segments, baseline=baseline))(boxes)
    progress = rollouts.station[:, steps - 1] - start_station
    progress_score = progress_scores(progress, ~collision & on_road, baseline=baseline)
    ttc_ok = jax.vmap(lambda b, v: ttc_within_bound(b, v, forecast, cfg=cfg,
                                                    baseline=baseline))(boxes, speed)
    comfort = jax.vmap(lambda a: comfortable(a, dt=cfg.scene.dt, baseline=baseline))(
        rollouts.accel[:, :steps])
    making_progress = progress_score >= baseline.metrics.making_progress_ratio
    w_progress, w_ttc, w_comfort = baseline.score_weights
    weighted = (w_progress * progress_score + w_ttc * ttc_ok + w_comfort * comfort) / (
        w_progress + w_ttc + w_comfort)
    score = (~collision & on_road & making_progress) * weighted
    return {"score": score, "at_fault_collision": collision, "drivable": on_road,
            "progress": progress, "ttc_ok": ttc_ok, "comfortable": comfort}


def pdm_closed_plan(scene: Scene, *, cfg: Config,
                    baseline: BaselineConfig = BaselineConfig()) -> PDMResult:
    """PDM-Closed-style planner on one scene -> PDMResult (plan (80, 3) x, y, heading).

    The best proposal has the highest score; a non-colliding proposal always beats a
    colliding one (both may score 0); ties go to the earliest (centreline, slowest first).
    """
    forecast = forecast_agents(scene, cfg.scene.future_steps, cfg=cfg)
    grid = pdm_proposal_grid(scene, cfg=cfg, baseline=baseline)
    rollouts = jax.vmap(lambda p: idm_rollout(scene, forecast, p, cfg=cfg,
                                              baseline=baseline))(grid)
    scored = score_rollouts(scene, rollouts, forecast, cfg=cfg, baseline=baseline)
    # Scores lie in [0, 1]: adding 1 for no collision ranks every safe proposal first.
    best = jnp.argmax(scored["score"] + (~scored["at_fault_collision"]).astype(jnp.float32))
    return PDMResult(plan=rollouts.poses[best], valid=path_usable(scene.paths_valid[0]),
                     proposals=rollouts.poses, scores=scored["score"],
                     at_fault_collision=scored["at_fault_collision"],
                     drivable=scored["drivable"], best=best.astype(jnp.int32))

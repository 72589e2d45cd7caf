"""Frozen configuration of the closed-loop simulator, nuPlan's metrics and the closed-loop
world (the bottom floor: dtpp_jax.config.Config holds them as `sim` and `world`).

Every simulator and metric constant comes from /work/shared/NUPLAN_METRICS.md. All are
hashable (usable as jit static arguments).
"""
from __future__ import annotations

import dataclasses
import math


@dataclasses.dataclass(frozen=True, kw_only=True)
class VehicleConfig:
    """Ego vehicle geometry and kinematic bicycle lags (metres, seconds, radians)."""

    wheelbase: float = 3.089
    width: float = 2.297
    length: float = 5.176
    rear_axle_to_center: float = 1.461  # the rear axle lies this far behind the box centre
    accel_time_constant: float = 0.2  # s, first-order lag on acceleration
    steer_time_constant: float = 0.05  # s, first-order lag on the steering angle
    max_steer: float = math.pi / 3  # rad, steering clip


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrackerConfig:
    """LQR tracker (longitudinal one-step LQR, lateral LQR over a short horizon)."""

    horizon_steps: int = 10  # lateral horizon and speed look-ahead (1 s at 0.1 s)
    longitudinal_q: float = 10.0  # gives a = -(10/11)(v0 - v_ref)
    longitudinal_r: float = 1.0
    lateral_q: tuple[float, float, float] = (1.0, 10.0, 0.0)  # [lat err, heading err, steer]
    lateral_r: float = 1.0
    stop_speed: float = 0.2  # m/s: below this (ego and reference) the stopping rule applies
    stop_gain: float = 0.5  # a = -stop_gain (v0 - v_ref) while stopping
    min_curvature_distance: float = 1e-3  # m: below this step length the curvature is 0


@dataclasses.dataclass(frozen=True, kw_only=True)
class IDMConfig:
    """Intelligent Driver Model of the reactive agents."""

    min_gap: float = 1.0  # s0, m
    headway: float = 1.5  # T, s
    max_accel: float = 1.0  # a, m/s^2
    comfort_decel: float = 2.0  # b, m/s^2
    exponent: float = 4.0  # delta
    accel_range: tuple[float, float] = (-2.0, 1.0)  # m/s^2 clip
    default_speed_limit: float = 10.0  # m/s, when the lane has none
    removal_distance: float = 100.0  # m from the ego
    no_leader_gap: float = 1e4  # m, stands in for an infinite gap


@dataclasses.dataclass(frozen=True, kw_only=True)
class MetricsConfig:
    """nuPlan closed-loop metric thresholds and weights."""

    dt: float = 0.1  # s between rollout steps
    # no_ego_at_fault_collisions
    stopped_speed: float = 0.05  # m/s
    rear_angle_deg: float = 150.0  # hit from behind when the object is further than this
    static_collision_penalty: float = 0.5  # per at-fault static-object collision
    # drivable_area_compliance
    drivable_margin: float = 0.3  # m a corner may stick out
    # driving_direction_compliance
    direction_window_steps: int = 11  # increments summed per window (1.1 s at 0.1 s)
    direction_thresholds: tuple[float, float] = (2.0, 6.0)  # m: 1 below the first, 0.5 below the second
    # ego_progress_along_expert_route / ego_is_making_progress
    min_progress: float = 2.0  # m
    making_progress_ratio: float = 0.2
    # m: a box centre this close to the route centreline is on the route (the route lane's
    # half width plus one more lane: nuPlan's roadblocks span all parallel lanes)
    route_corridor: float = 5.25
    # time_to_collision_within_bound
    ttc_horizon_steps: int = 29  # projections at 0.1 .. 2.9 s
    ttc_bound: float = 0.95  # s
    ttc_ahead_deg: float = 30.0
    ttc_behind_deg: float = 150.0
    ttc_stopped_speed: float = 0.005  # m/s
    # speed_limit_compliance
    max_overspeed: float = 2.23  # m/s
    # ego_is_comfortable: thresholds
    min_lon_accel: float = -4.05
    max_lon_accel: float = 2.40
    max_abs_lat_accel: float = 4.89
    max_abs_jerk: float = 8.37
    max_abs_lon_jerk: float = 4.13
    max_abs_yaw_rate: float = 0.95
    max_abs_yaw_accel: float = 1.93
    # ego_is_comfortable: Savitzky-Golay (window, poly order)
    accel_filter: tuple[int, int] = (8, 2)
    jerk_filter: tuple[int, int] = (15, 2)
    yaw_rate_filter: tuple[int, int] = (5, 2)
    yaw_accel_filter: tuple[int, int] = (5, 3)
    # aggregate score weights (progress, ttc, speed limit, comfort)
    score_weights: tuple[float, float, float, float] = (5.0, 5.0, 4.0, 2.0)


@dataclasses.dataclass(frozen=True, kw_only=True)
class SimConfig:
    """Everything the simulator pieces need."""

    vehicle: VehicleConfig = VehicleConfig()
    tracker: TrackerConfig = TrackerConfig()
    idm: IDMConfig = IDMConfig()
    metrics: MetricsConfig = MetricsConfig()


@dataclasses.dataclass(frozen=True, kw_only=True)
class WorldConfig:
    """Padded maxima and selection radii of a SimScenario.

    The defaults cover the shared ScenarioNet scenes (at most 211 objects and 253 lanes
    within 100 m of the ego's log, 16 crosswalks, 6 successors); two Waymo lanes of 549 and
    736 points are resampled to `lane_points` (counted as 'lane_points').
    """

    max_objects: int = 256  # N
    max_lanes: int = 256  # L
    lane_points: int = 512  # Q, whole lane centre lines (longer ones are resampled)
    max_successors: int = 8
    max_crosswalks: int = 32  # C
    path_samples: int = 6000  # S_world: 600 m at 0.1 m, a 15 s rollout at 30 m/s + 150 m
    route_points: int = 1200  # R, expert route centreline
    route_spacing_m: float = 0.5
    object_radius_m: float = 150.0
    map_radius_m: float = 100.0  # 80 m scene radius + room for the ego to leave its log
    route_lookahead_steps: int = 80  # route lanes: matched up to this far past the window
    # Reference paths must follow the expert's route: within this of its driven line over
    # their first route_path_check_m (sim.world_paths.route_following_paths; 0 = off).
    route_path_tolerance_m: float = 4.5
    route_path_check_m: float = 80.0
    max_drivable_polygons: int = 1024  # G road-corridor quads (the shared scenes need <= 813)
    corridor_spacing_m: float = 2.0  # lane samples of the corridors, at most this far apart
    corridor_cap_m: float = 5.0  # the widest a corridor reaches either side of its lane
    drivable_radius_m: float = 20.0  # corridors kept within this of the ego's logged path

"""Frozen configuration of the closed-loop simulator and nuPlan's metrics.

Every constant comes from /work/shared/NUPLAN_METRICS.md. These dataclasses live here (not in
dtpp_jax/config.py) so that the simulator is self-contained; `Config` can hold a `SimConfig`
later without any change to these fields. All are hashable (usable as jit static arguments).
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

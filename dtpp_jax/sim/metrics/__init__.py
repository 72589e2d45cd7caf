"""nuPlan closed-loop metrics on a whole Rollout, registered by name.

Every metric is `fn(rollout, *, cfg: SimConfig) -> MetricResult(value (), valid ())`, pure and
vmappable over a leading batch of rollouts. `METRICS` lists them for the evaluator. The
definitions follow nuplan-devkit; docs/metrics.md lists them and every remaining difference.
"""
from __future__ import annotations

from typing import Callable

from dtpp_jax.sim.metrics.collisions import CollisionEvents, collision_events, no_ego_at_fault_collisions
from dtpp_jax.sim.metrics.comfort import (comfort_checks, comfort_signals, ego_is_comfortable,
                                          raw_accelerations)
from dtpp_jax.sim.metrics.direction import driving_direction_compliance, lane_progress, sticky_lanes
from dtpp_jax.sim.metrics.drivable import corner_outside_distances, drivable_area_compliance
from dtpp_jax.sim.metrics.progress import (ego_is_making_progress, ego_progress_along_expert_route,
                                           progress_ratio, route_progress)
from dtpp_jax.sim.metrics.speed_limit import speed_limit_compliance
from dtpp_jax.sim.metrics.ttc import time_to_collision, time_to_collision_within_bound
from dtpp_jax.sim.metrics.containers import (BICYCLE, PEDESTRIAN, STATIC, VEHICLE, MetricMap, MetricResult,
                                        Rollout)
from dtpp_jax.config_sim import SimConfig

MetricFn = Callable[..., MetricResult]

METRICS: dict[str, MetricFn] = {
    "no_ego_at_fault_collisions": no_ego_at_fault_collisions,
    "drivable_area_compliance": drivable_area_compliance,
    "driving_direction_compliance": driving_direction_compliance,
    "ego_is_making_progress": ego_is_making_progress,
    "ego_progress_along_expert_route": ego_progress_along_expert_route,
    "time_to_collision_within_bound": time_to_collision_within_bound,
    "speed_limit_compliance": speed_limit_compliance,
    "ego_is_comfortable": ego_is_comfortable,
}


def evaluate_metrics(rollout: Rollout, *, cfg: SimConfig = SimConfig(),
                     names: tuple[str, ...] | None = None) -> dict[str, MetricResult]:
    """Run the named metrics (all by default) on one rollout -> {name: MetricResult}."""
    names = tuple(METRICS) if names is None else names
    unknown = [n for n in names if n not in METRICS]
    if unknown:
        raise KeyError(f"unknown metric(s) {unknown}; registered: {sorted(METRICS)}")
    return {name: METRICS[name](rollout, cfg=cfg) for name in names}


__all__ = ["METRICS", "MetricFn", "MetricMap", "MetricResult", "Rollout", "CollisionEvents",
           "VEHICLE", "PEDESTRIAN", "BICYCLE", "STATIC", "evaluate_metrics", "collision_events",
           "comfort_checks", "comfort_signals", "corner_outside_distances", "lane_progress",
           "progress_ratio", "raw_accelerations", "route_progress", "sticky_lanes",
           "time_to_collision", *METRICS]

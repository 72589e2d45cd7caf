"""ego_progress_along_expert_route and ego_is_making_progress.

Progress of a trajectory (ego or expert) is measured at the vehicle's box centre along the
expert's route centreline, as nuPlan sums it per frame: a frame whose centre lies within
MetricsConfig.route_corridor of the route adds the arc-length change since the last frame
on the route; a frame off the route adds 0. The sum telescopes to
s(last frame on the route) - s(first frame) (0 when no frame is on the route).
ratio = 0 if ego progress < -min_progress, else
min(1, max(ego, min_progress) / max(expert, min_progress)) (min_progress = 2 m).
ego_is_making_progress = 1 if ratio >= 0.2. Without a route (fewer than two valid points)
nuPlan scores the ratio 1.0: both metrics are then 1.0, and always valid.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from dtpp_jax.sim import bicycle, geometry
from dtpp_jax.sim.metrics.containers import MetricResult, Rollout
from dtpp_jax.config_sim import SimConfig


def route_progress(centres, route, route_valid, *, corridor: float):
    """() m: progress of box centres (T, 2) along a route (R, 2) with mask (R,) (module
    docstring), counting only frames within `corridor` m of the route."""
    projection = jax.vmap(geometry.project_to_polyline, in_axes=(0, None, None))(
        centres, route, route_valid)
    on_route = projection["distance"] <= corridor  # (T,)
    frames = jnp.arange(centres.shape[0])
    last_on_route = jnp.max(jnp.where(on_route, frames, -1))
    end = projection["s"][jnp.maximum(last_on_route, 0)]
    return jnp.where(last_on_route >= 0, end - projection["s"][0], 0.0)


def _centres(poses, cfg: SimConfig):
    """Box centres (T, 2) of rear-axle poses (T, >= 3)."""
    return bicycle.rear_axle_to_center_box(poses[:, :3], cfg=cfg.vehicle)[:, :2]


def _route_usable(rollout: Rollout):
    return jnp.sum(rollout.route_valid) >= 2


def progress_ratio(rollout: Rollout, *, cfg: SimConfig = SimConfig()):
    """() ego / expert progress ratio in [0, 1] (module docstring); 1.0 without a route."""
    m = cfg.metrics
    floor = m.min_progress
    ego = route_progress(_centres(rollout.ego, cfg), rollout.route, rollout.route_valid,
                         corridor=m.route_corridor)
    expert = route_progress(_centres(rollout.expert, cfg), rollout.route, rollout.route_valid,
                            corridor=m.route_corridor)
    ratio = jnp.minimum(1.0, jnp.maximum(ego, floor) / jnp.maximum(expert, floor))
    ratio = jnp.where(ego < -floor, 0.0, ratio)
    return jnp.where(_route_usable(rollout), ratio, 1.0)


def ego_progress_along_expert_route(rollout: Rollout, *,
                                    cfg: SimConfig = SimConfig()) -> MetricResult:
    """Progress ratio (module docstring). Always valid."""
    return MetricResult(value=progress_ratio(rollout, cfg=cfg), valid=jnp.array(True))


def ego_is_making_progress(rollout: Rollout, *, cfg: SimConfig = SimConfig()) -> MetricResult:
    """1 if the progress ratio is >= making_progress_ratio (0.2), else 0. Always valid."""
    value = jnp.where(progress_ratio(rollout, cfg=cfg) >= cfg.metrics.making_progress_ratio, 1.0, 0.0)
    return MetricResult(value=value, valid=jnp.array(True))

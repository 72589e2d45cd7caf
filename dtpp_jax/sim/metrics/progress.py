"""ego_progress_along_expert_route and ego_is_making_progress.

Progress = arc length along the expert's route centreline of the last rear-axle position
minus that of the first. ratio = 0 if ego progress < -min_progress, else
min(1, max(ego, min_progress) / max(expert, min_progress)) (min_progress = 2 m).
ego_is_making_progress = 1 if ratio >= 0.2.
"""
from __future__ import annotations

import jax.numpy as jnp

from dtpp_jax.sim import geometry
from dtpp_jax.sim.metrics.containers import MetricResult, Rollout
from dtpp_jax.sim.sim_config import SimConfig


def route_progress(positions, route, route_valid):
    """() m: progress along a route (R, 2) with mask (R,) from positions[0] to positions[-1]."""
    start = geometry.project_to_polyline(positions[0], route, route_valid)["s"]
    end = geometry.project_to_polyline(positions[-1], route, route_valid)["s"]
    return end - start


def progress_ratio(rollout: Rollout, *, cfg: SimConfig = SimConfig()):
    """() ego / expert progress ratio in [0, 1] (module docstring)."""
    floor = cfg.metrics.min_progress
    ego = route_progress(rollout.ego[:, :2], rollout.route, rollout.route_valid)
    expert = route_progress(rollout.expert[:, :2], rollout.route, rollout.route_valid)
    ratio = jnp.minimum(1.0, jnp.maximum(ego, floor) / jnp.maximum(expert, floor))
    return jnp.where(ego < -floor, 0.0, ratio)


def _route_usable(rollout: Rollout):
    return jnp.sum(rollout.route_valid) >= 2


def ego_progress_along_expert_route(rollout: Rollout, *,
                                    cfg: SimConfig = SimConfig()) -> MetricResult:
    """Progress ratio; invalid without a route of at least two points."""
    return MetricResult(value=progress_ratio(rollout, cfg=cfg), valid=_route_usable(rollout))


def ego_is_making_progress(rollout: Rollout, *, cfg: SimConfig = SimConfig()) -> MetricResult:
    """1 if the progress ratio is >= making_progress_ratio (0.2), else 0."""
    value = jnp.where(progress_ratio(rollout, cfg=cfg) >= cfg.metrics.making_progress_ratio, 1.0, 0.0)
    return MetricResult(value=value, valid=_route_usable(rollout))

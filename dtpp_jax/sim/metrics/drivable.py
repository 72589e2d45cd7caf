"""drivable_area_compliance: 0 if any ego corner is >= margin (0.3 m) outside the drivable area."""
from __future__ import annotations

import jax.numpy as jnp

from dtpp_jax.sim.metrics import ego_geometry, map_queries
from dtpp_jax.sim.metrics.containers import MetricResult, Rollout
from dtpp_jax.config_sim import SimConfig


def corner_outside_distances(rollout: Rollout, *, cfg: SimConfig = SimConfig()):
    """(T, 4) m: how far each ego corner lies outside the drivable area (0 inside)."""
    corners = ego_geometry.ego_corners(rollout, cfg=cfg)
    steps = corners.shape[0]
    return map_queries.distance_outside_drivable(corners.reshape(steps * 4, 2),
                                                 rollout.map).reshape(steps, 4)


def drivable_area_compliance(rollout: Rollout, *, cfg: SimConfig = SimConfig()) -> MetricResult:
    """1 if every corner stays within `drivable_margin` of the drivable area, else 0."""
    outside = corner_outside_distances(rollout, cfg=cfg)
    value = jnp.where(jnp.any(outside >= cfg.metrics.drivable_margin), 0.0, 1.0)
    return MetricResult(value=value, valid=jnp.array(True))

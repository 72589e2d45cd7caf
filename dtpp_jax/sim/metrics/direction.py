"""driving_direction_compliance: no sustained driving against the lane direction.

Each step's progress is measured along the lane the ego's rear axle is in now (the nearest
lane containing it; 0 when in no lane): s(p_t) - s(p_{t-1}) on that lane. Over every 1 s
window (11 samples = 10 increments) the progress is summed; m = max(0, -min window sum).
Score 1 if m < 2 m, 0.5 if m < 6 m, else 0.
"""
from __future__ import annotations

import jax.numpy as jnp

from dtpp_jax.sim.metrics import map_queries
from dtpp_jax.sim.metrics.containers import MetricResult, Rollout
from dtpp_jax.sim.sim_config import SimConfig


def lane_progress(rollout: Rollout):
    """(T,) m: per-step progress along the current lane (0 at t = 0 and outside lanes)."""
    lanes = map_queries.lane_projections(rollout.ego[:, :2], rollout.map)  # (T, L) each
    distance = jnp.where(lanes["inside"], lanes["distance"], jnp.inf)[1:]
    lane = jnp.argmin(distance, axis=-1)[:, None]  # the current lane at steps 1 .. T-1
    now = jnp.take_along_axis(lanes["s"][1:], lane, axis=-1)[:, 0]
    before = jnp.take_along_axis(lanes["s"][:-1], lane, axis=-1)[:, 0]
    increments = jnp.where(jnp.any(lanes["inside"][1:], axis=-1), now - before, 0.0)
    return jnp.concatenate([jnp.zeros((1,), increments.dtype), increments])


def worst_window_regress(rollout: Rollout, *, cfg: SimConfig = SimConfig()):
    """() m: the largest backwards progress over any window of `direction_window_steps` samples."""
    window = cfg.metrics.direction_window_steps
    steps = rollout.ego.shape[0]
    if steps < window:
        raise ValueError(f"driving_direction_compliance: rollout field 'ego' has {steps} steps, "
                         f"expected at least {window}")
    cumulative = jnp.cumsum(lane_progress(rollout))
    window_sums = cumulative[window - 1:] - cumulative[:steps - window + 1]
    return jnp.maximum(0.0, -jnp.min(window_sums))


def driving_direction_compliance(rollout: Rollout, *, cfg: SimConfig = SimConfig()) -> MetricResult:
    """1, 0.5 or 0 by the worst 1 s backwards progress (see module docstring)."""
    regress = worst_window_regress(rollout, cfg=cfg)
    low, high = cfg.metrics.direction_thresholds
    value = jnp.where(regress < low, 1.0, jnp.where(regress < high, 0.5, 0.0))
    return MetricResult(value=value, valid=jnp.array(True))

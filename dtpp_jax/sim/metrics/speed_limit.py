"""speed_limit_compliance: 1 - sum(max(0, |v| - limit) dt) / (2.23 m/s x duration), floored at 0.

As nuPlan: the duration is the last minus the first timestamp, (T - 1) dt, while the sum
runs over all T samples; a step without a known limit never violates, and a rollout without
any speed-limit data scores 1.0 (always valid, so it keeps its weight in the score).
"""
from __future__ import annotations

import jax.numpy as jnp

from dtpp_jax.sim.metrics.containers import MetricResult, Rollout
from dtpp_jax.config_sim import SimConfig


def speed_limit_compliance(rollout: Rollout, *, cfg: SimConfig = SimConfig()) -> MetricResult:
    """Score in [0, 1] (module docstring). Always valid."""
    m = cfg.metrics
    excess = jnp.maximum(jnp.abs(rollout.ego[:, 3]) - rollout.speed_limit, 0.0)
    excess = jnp.where(rollout.speed_limit_valid, excess, 0.0)
    steps = rollout.ego.shape[0]
    if steps < 2:  # no duration: nuPlan scores 1.0
        return MetricResult(value=jnp.float32(1.0), valid=jnp.array(True))
    duration = (steps - 1) * m.dt
    value = jnp.maximum(0.0, 1.0 - jnp.sum(excess) * m.dt / (m.max_overspeed * duration))
    return MetricResult(value=value, valid=jnp.array(True))

"""speed_limit_compliance: 1 - sum(max(0, |v| - limit) dt) / (2.23 m/s x duration), floored at 0.

The duration is T dt (each of the T samples stands for dt seconds), so a constant excess e
gives 1 - e / 2.23. Steps without a known limit never violate.
"""
from __future__ import annotations

import jax.numpy as jnp

from dtpp_jax.sim.metrics.containers import MetricResult, Rollout
from dtpp_jax.sim.sim_config import SimConfig


def speed_limit_compliance(rollout: Rollout, *, cfg: SimConfig = SimConfig()) -> MetricResult:
    """Score in [0, 1]; valid when at least one step has a known limit."""
    excess = jnp.maximum(jnp.abs(rollout.ego[:, 3]) - rollout.speed_limit, 0.0)
    excess = jnp.where(rollout.speed_limit_valid, excess, 0.0)
    duration = rollout.ego.shape[0] * cfg.metrics.dt
    value = jnp.maximum(0.0, 1.0 - jnp.sum(excess) * cfg.metrics.dt / (cfg.metrics.max_overspeed * duration))
    return MetricResult(value=value, valid=jnp.any(rollout.speed_limit_valid))

"""ego_is_comfortable: smoothed accelerations, jerks and yaw dynamics within nuPlan's bounds.

Signals (Savitzky-Golay, windows/orders from MetricsConfig):
lon accel = SG(accel; 8, 2); lat accel = SG(v x yaw_rate; 8, 2) (centripetal at the rear axle);
jerk = SG'(|(lon, lat) accel|; 15, 2); lon jerk = SG'(accel; 15, 2);
yaw rate = SG'(unwrapped yaw; 5, 2); yaw accel = SG''(unwrapped yaw; 5, 3).
"""
from __future__ import annotations

import jax.numpy as jnp

from dtpp_jax.sim.metrics.containers import MetricResult, Rollout
from dtpp_jax.sim.savgol import savgol_filter
from dtpp_jax.sim.sim_config import SimConfig


def comfort_signals(rollout: Rollout, *, cfg: SimConfig = SimConfig()) -> dict:
    """Dict of (T,) signals: lon_accel, lat_accel (m/s^2), jerk, lon_jerk (m/s^3),
    yaw_rate (rad/s), yaw_accel (rad/s^2)."""
    m = cfg.metrics
    accel = rollout.ego[:, 4]
    lateral = rollout.ego[:, 3] * rollout.ego[:, 5]
    yaw = jnp.unwrap(rollout.ego[:, 2])
    magnitude = jnp.hypot(accel, lateral)
    return {
        "lon_accel": savgol_filter(accel, *m.accel_filter),
        "lat_accel": savgol_filter(lateral, *m.accel_filter),
        "jerk": savgol_filter(magnitude, *m.jerk_filter, deriv=1, delta=m.dt),
        "lon_jerk": savgol_filter(accel, *m.jerk_filter, deriv=1, delta=m.dt),
        "yaw_rate": savgol_filter(yaw, *m.yaw_rate_filter, deriv=1, delta=m.dt),
        "yaw_accel": savgol_filter(yaw, *m.yaw_accel_filter, deriv=2, delta=m.dt),
    }


def comfort_checks(rollout: Rollout, *, cfg: SimConfig = SimConfig()) -> dict:
    """Dict of () bool, one per bound: True when the signal stays inside it at every step."""
    m = cfg.metrics
    s = comfort_signals(rollout, cfg=cfg)
    return {
        "lon_accel": jnp.all((s["lon_accel"] > m.min_lon_accel) & (s["lon_accel"] < m.max_lon_accel)),
        "lat_accel": jnp.all(jnp.abs(s["lat_accel"]) < m.max_abs_lat_accel),
        "jerk": jnp.all(jnp.abs(s["jerk"]) < m.max_abs_jerk),
        "lon_jerk": jnp.all(jnp.abs(s["lon_jerk"]) < m.max_abs_lon_jerk),
        "yaw_rate": jnp.all(jnp.abs(s["yaw_rate"]) < m.max_abs_yaw_rate),
        "yaw_accel": jnp.all(jnp.abs(s["yaw_accel"]) < m.max_abs_yaw_accel),
    }


def ego_is_comfortable(rollout: Rollout, *, cfg: SimConfig = SimConfig()) -> MetricResult:
    """1 if every comfort bound holds at every step, else 0. Always valid."""
    checks = comfort_checks(rollout, cfg=cfg)
    value = jnp.where(jnp.all(jnp.stack(list(checks.values()))), 1.0, 0.0)
    return MetricResult(value=value, valid=jnp.array(True))

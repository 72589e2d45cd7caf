"""ego_is_comfortable: nuPlan's six comfort bounds on Savitzky-Golay smoothed signals.

The raw signals are those nuPlan's closed loop records with its kinematic bicycle (rear-axle
acceleration (a, 0), angular velocity w = v tan(steer) / L, angular acceleration
alpha = (w_t - w_{t-1}) / dt), taken as nuPlan's DynamicCarState reports them:
- longitudinal acceleration at the box centre: a + d (w^2 + alpha), d = rear_axle_to_center
  (nuPlan's rigid-body shift adds both terms to the x component);
- lateral acceleration at the centre: the rear-axle lateral acceleration, 0 in the bicycle;
- acceleration magnitude: |rear-axle acceleration| = |a|.
Smoothing (windows / orders from MetricsConfig; scipy's savgol_filter, mode "interp"):
lon / lat accel = SG(raw; 8, 2); jerk = SG'(SG(|a|; 8, 2); 15, 2);
lon jerk = SG'(SG(lon raw; 8, 2); 15, 2); yaw rate = SG'(unwrapped yaw; 5, 2);
yaw accel = SG''(unwrapped yaw; 5, 3). Every bound is strict (value inside the open interval).
alpha at step 0 repeats alpha at step 1 (the rollout does not record the initial state's
angular acceleration).
"""
from __future__ import annotations

import jax.numpy as jnp

from dtpp_jax.sim.metrics.containers import MetricResult, Rollout
from dtpp_jax.sim.savgol import savgol_filter
from dtpp_jax.config_sim import SimConfig


def yaw_acceleration(rollout: Rollout, *, cfg: SimConfig = SimConfig()):
    """(T,) rad/s^2: backward difference of the recorded yaw rate (step 0 repeats step 1)."""
    yaw_rate = rollout.ego[:, 5]
    change = jnp.diff(yaw_rate) / cfg.metrics.dt  # (T - 1,)
    return jnp.concatenate([change[:1], change])


def raw_accelerations(rollout: Rollout, *, cfg: SimConfig = SimConfig()) -> dict:
    """Dict of (T,) m/s^2 unsmoothed signals: lon (centre), lat (centre), magnitude (rear axle)."""
    accel, yaw_rate = rollout.ego[:, 4], rollout.ego[:, 5]
    shift = cfg.vehicle.rear_axle_to_center
    lon = accel + shift * (yaw_rate ** 2 + yaw_acceleration(rollout, cfg=cfg))
    return {"lon": lon, "lat": jnp.zeros_like(accel), "magnitude": jnp.abs(accel)}


def comfort_signals(rollout: Rollout, *, cfg: SimConfig = SimConfig()) -> dict:
    """Dict of (T,) signals: lon_accel, lat_accel (m/s^2), jerk, lon_jerk (m/s^3),
    yaw_rate (rad/s), yaw_accel (rad/s^2)."""
    m = cfg.metrics
    raw = raw_accelerations(rollout, cfg=cfg)
    smooth = {name: savgol_filter(signal, *m.accel_filter) for name, signal in raw.items()}
    yaw = jnp.unwrap(rollout.ego[:, 2])
    return {
        "lon_accel": smooth["lon"],
        "lat_accel": smooth["lat"],
        "jerk": savgol_filter(smooth["magnitude"], *m.jerk_filter, deriv=1, delta=m.dt),
        "lon_jerk": savgol_filter(smooth["lon"], *m.jerk_filter, deriv=1, delta=m.dt),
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

"""Kinematic bicycle ego model with first-order actuator lags (rear-axle reference).

Per step of `dt` seconds: the commanded acceleration and the steering angle implied by the
commanded steering rate pass through first-order lags (discretised as
x += dt / (dt + tau) * (target - x)); then forward Euler:
x += v cos(psi) dt, y += v sin(psi) dt, psi += v tan(delta) / L dt, v += a dt,
delta += steering_rate dt, clipped to +-max_steer.
"""
from __future__ import annotations

from typing import Any

import jax.numpy as jnp
from flax import struct

from dtpp_jax.geometry import wrap_angle
from dtpp_jax.sim import geometry
from dtpp_jax.config_sim import VehicleConfig


@struct.dataclass
class EgoState:
    """Ego state at the rear axle. Every field has the same shape (...) (scalars per ego).

    Fields: x, y (m, world frame), yaw (rad), v (m/s, longitudinal), accel (m/s^2, after the
    lag), steer (rad, tyre steering angle after the lag), steer_rate (rad/s, realised over the
    last step), yaw_rate (rad/s, v tan(steer) / wheelbase).
    """

    x: Any
    y: Any
    yaw: Any
    v: Any
    accel: Any
    steer: Any
    steer_rate: Any
    yaw_rate: Any

    def pose(self):
        """Rear-axle pose (..., 3): x, y, yaw."""
        return jnp.stack([self.x, self.y, self.yaw], axis=-1)


def initial_state(x, y, yaw, v, accel=0.0, steer=0.0, *, cfg: VehicleConfig = VehicleConfig()):
    """EgoState from a rear-axle pose (m, rad), speed (m/s), acceleration and steering angle."""
    x, y, yaw, v, accel, steer = (jnp.asarray(a, jnp.float32)
                                  for a in jnp.broadcast_arrays(x, y, yaw, v, accel, steer))
    return EgoState(x=x, y=y, yaw=yaw, v=v, accel=accel, steer=steer,
                    steer_rate=jnp.zeros_like(x), yaw_rate=v * jnp.tan(steer) / cfg.wheelbase)


def bicycle_step(state: EgoState, accel_command, steer_rate_command, dt: float = 0.1, *,
                 cfg: VehicleConfig = VehicleConfig()) -> EgoState:
    """Propagate one step of `dt` s from commands (m/s^2, rad/s, shape of the state fields)."""
    accel = state.accel + dt / (dt + cfg.accel_time_constant) * (accel_command - state.accel)
    ideal_steer = state.steer + steer_rate_command * dt
    lagged_steer = state.steer + dt / (dt + cfg.steer_time_constant) * (ideal_steer - state.steer)
    steer_rate = (lagged_steer - state.steer) / dt
    # Euler: positions and heading use the current speed and steering angle.
    yaw_rate = state.v * jnp.tan(state.steer) / cfg.wheelbase
    steer = jnp.clip(state.steer + steer_rate * dt, -cfg.max_steer, cfg.max_steer)
    v = state.v + accel * dt
    return EgoState(
        x=state.x + state.v * jnp.cos(state.yaw) * dt,
        y=state.y + state.v * jnp.sin(state.yaw) * dt,
        yaw=wrap_angle(state.yaw + yaw_rate * dt),
        v=v, accel=accel, steer=steer, steer_rate=(steer - state.steer) / dt,
        yaw_rate=v * jnp.tan(steer) / cfg.wheelbase)


def center_box(state: EgoState, *, cfg: VehicleConfig = VehicleConfig()):
    """Ego box (..., 5) [x, y, yaw, length, width] centred on the vehicle, not the rear axle."""
    cx = state.x + cfg.rear_axle_to_center * jnp.cos(state.yaw)
    cy = state.y + cfg.rear_axle_to_center * jnp.sin(state.yaw)
    return geometry.make_box(cx, cy, state.yaw, cfg.length, cfg.width)


def rear_axle_to_center_box(pose, *, cfg: VehicleConfig = VehicleConfig()):
    """Rear-axle poses (..., 3) [x, y, yaw] -> centred ego boxes (..., 5)."""
    cx = pose[..., 0] + cfg.rear_axle_to_center * jnp.cos(pose[..., 2])
    cy = pose[..., 1] + cfg.rear_axle_to_center * jnp.sin(pose[..., 2])
    return geometry.make_box(cx, cy, pose[..., 2], cfg.length, cfg.width)


def metric_row(state: EgoState):
    """The state as a rollout row (..., 6) [x, y, yaw, v, accel, yaw_rate] (metrics.EGO_COLUMNS)."""
    return jnp.stack([state.x, state.y, state.yaw, state.v, state.accel, state.yaw_rate], axis=-1)

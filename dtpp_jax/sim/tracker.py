"""LQR trajectory tracker (nuPlan-style) driving the kinematic bicycle.

Longitudinal: one-step LQR on speed towards the reference speed `horizon_steps` ahead, with
the command held for that horizon (A = 1, B = horizon * dt): with the defaults
a = -(10 / 11)(v0 - v_ref).
Lateral: state z = [lateral error, heading error, steering angle] w.r.t. the reference pose now,
a linear time-varying model over `horizon_steps` steps (speeds from the longitudinal command,
curvatures from the reference; tan(steer) linearised around the reference steering angle),
one constant steering rate u for the whole horizon, cost z_N' Q z_N + R u^2.
Stopping rule: if v_ref <= 0.2 and v0 <= 0.2 m/s: a = -0.5 (v0 - v_ref) and u = 0.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from dtpp_jax.geometry import wrap_angle
from dtpp_jax.sim import bicycle, geometry
from dtpp_jax.sim.bicycle import EgoState
from dtpp_jax.config_sim import SimConfig


def reference_from_plan(state: EgoState, plan):
    """Prepend the current rear-axle pose to a plan (T, 3) at t = dt .. T dt -> (T + 1, 3)."""
    return jnp.concatenate([state.pose()[None, :].astype(plan.dtype), plan], axis=0)


def reference_profiles(reference, dt: float, *, cfg: SimConfig = SimConfig()):
    """Signed speeds (T-1,) m/s and curvatures (T-1,) 1/m between consecutive reference poses.

    reference: (T, 3) rear-axle x, y (m), heading (rad) at t = 0, dt, 2 dt, ... (row 0 = now).
    The speed is the step projected on the heading (negative when reversing).
    """
    step = reference[1:, :2] - reference[:-1, :2]
    along = jnp.sum(step * geometry.heading_vector(reference[:-1, 2]), axis=-1)
    turn = wrap_angle(reference[1:, 2] - reference[:-1, 2])
    moving = jnp.abs(along) > cfg.tracker.min_curvature_distance
    curvature = jnp.where(moving, turn / jnp.where(moving, along, 1.0), 0.0)
    return along / dt, curvature


def tracker_commands(state: EgoState, reference, dt: float = 0.1, *,
                     cfg: SimConfig = SimConfig()):
    """Acceleration (m/s^2) and steering-rate (rad/s) commands, () each, for one ego.

    reference: (T, 3) rear-axle poses at 0.1 s spacing starting now (T >= horizon + 2).
    """
    horizon = cfg.tracker.horizon_steps
    if reference.ndim != 2 or reference.shape[-1] != 3 or reference.shape[0] < horizon + 2:
        raise ValueError(f"tracker: reference_traj has shape {reference.shape}, expected "
                         f"(T, 3) with T >= {horizon + 2}")
    speeds, curvatures = reference_profiles(reference, dt, cfg=cfg)
    reference_speed = speeds[horizon]
    accel = _longitudinal_lqr(state.v, reference_speed, horizon * dt, cfg=cfg)
    steer_rate = _lateral_lqr(state, reference[0], accel, curvatures[:horizon], dt, cfg=cfg)
    stopping = (reference_speed <= cfg.tracker.stop_speed) & (state.v <= cfg.tracker.stop_speed)
    accel = jnp.where(stopping, -cfg.tracker.stop_gain * (state.v - reference_speed), accel)
    return accel, jnp.where(stopping, 0.0, steer_rate)


def track_step(state: EgoState, reference, dt: float = 0.1, *,
               cfg: SimConfig = SimConfig()) -> EgoState:
    """One closed-loop step: LQR commands from `reference` (T, 3), then the bicycle over dt s."""
    accel, steer_rate = tracker_commands(state, reference, dt, cfg=cfg)
    return bicycle.bicycle_step(state, accel, steer_rate, dt, cfg=cfg.vehicle)


def _longitudinal_lqr(speed, reference_speed, gain_time: float, *, cfg: SimConfig):
    """argmin_a q (v0 + gain_time a - v_ref)^2 + r a^2 -> () m/s^2."""
    q, r = cfg.tracker.longitudinal_q, cfg.tracker.longitudinal_r
    return -gain_time * q * (speed - reference_speed) / (gain_time ** 2 * q + r)


def _lateral_lqr(state: EgoState, reference_pose, accel, curvatures, dt: float, *,
                 cfg: SimConfig):
    """Constant steering rate (rad/s) minimising the lateral cost after the horizon -> ()."""
    offset = jnp.stack([state.x - reference_pose[0], state.y - reference_pose[1]])
    normal = geometry.heading_vector(reference_pose[2] + 0.5 * jnp.pi)
    initial = jnp.stack([jnp.sum(offset * normal), wrap_angle(state.yaw - reference_pose[2]),
                         state.steer])
    speeds = state.v + accel * dt * jnp.arange(curvatures.shape[0], dtype=jnp.float32)
    transition, input_gain, drift = _lateral_rollout_matrices(speeds, curvatures, dt, cfg=cfg)
    weights = jnp.diag(jnp.asarray(cfg.tracker.lateral_q, jnp.float32))
    free_end = transition @ initial + drift
    hessian = input_gain @ weights @ input_gain + cfg.tracker.lateral_r
    return -(input_gain @ weights @ free_end) / hessian


def _lateral_rollout_matrices(speeds, curvatures, dt: float, *, cfg: SimConfig):
    """Compose z_N = Phi z_0 + Gamma u + G over the horizon: (3, 3), (3,), (3,)."""
    wheelbase = cfg.vehicle.wheelbase

    def one_step(carry, profile):
        phi, gamma, drift = carry
        speed, curvature = profile
        reference_steer = jnp.arctan(wheelbase * curvature)
        steer_gain = speed * dt / (wheelbase * jnp.cos(reference_steer) ** 2)
        a = jnp.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], jnp.float32)
        a = a.at[0, 1].set(speed * dt).at[1, 2].set(steer_gain)
        affine = jnp.stack([0.0, -steer_gain * reference_steer, 0.0])
        control = jnp.array([0.0, 0.0, dt], jnp.float32)
        return (a @ phi, a @ gamma + control, a @ drift + affine), None

    init = (jnp.eye(3, dtype=jnp.float32), jnp.zeros((3,), jnp.float32), jnp.zeros((3,), jnp.float32))
    (phi, gamma, drift), _ = jax.lax.scan(one_step, init, (speeds, curvatures))
    return phi, gamma, drift

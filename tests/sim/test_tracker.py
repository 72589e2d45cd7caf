"""LQR tracker + kinematic bicycle: convergence, bounded circle tracking, stopping rule."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtpp_jax.sim import bicycle, tracker
from dtpp_jax.config_sim import SimConfig

CFG = SimConfig()
DT = 0.1
T_REF = 81


def _line_reference(state, speed):
    """Reference along y = 0 at `speed`, starting at the ego's projection."""
    t = jnp.arange(T_REF, dtype=jnp.float32) * DT
    return jnp.stack([state.x + speed * t, jnp.zeros_like(t), jnp.zeros_like(t)], axis=-1)


def _circle_reference(state, speed, radius):
    """Counter-clockwise circle around the origin, starting at the ego's polar angle."""
    phi = jnp.arctan2(state.y, state.x) + speed * jnp.arange(T_REF, dtype=jnp.float32) * DT / radius
    return jnp.stack([radius * jnp.cos(phi), radius * jnp.sin(phi), phi + 0.5 * jnp.pi], axis=-1)


def _rollout(state, make_reference, steps):
    def step(carry, _):
        new = tracker.track_step(carry, make_reference(carry), DT, cfg=CFG)
        return new, new
    return jax.lax.scan(step, state, None, length=steps)


def test_straight_reference_converges_for_a_batch():
    starts = bicycle.initial_state(jnp.array([0.0, 0.0]), jnp.array([1.0, -1.5]),
                                   jnp.array([0.0, 0.2]), jnp.array([5.0, 12.0]))
    speeds = jnp.array([10.0, 8.0])
    run = jax.jit(jax.vmap(lambda s, v: _rollout(s, lambda c: _line_reference(c, v), 150)))
    final, history = run(starts, speeds)
    np.testing.assert_array_less(np.abs(final.y), 0.05)
    np.testing.assert_array_less(np.abs(final.yaw), 0.01)
    np.testing.assert_allclose(final.v, speeds, atol=0.05)
    # The correction itself is smooth: the steering never saturates.
    assert np.max(np.abs(history.steer)) < CFG.vehicle.max_steer


def test_longitudinal_command_matches_the_one_step_lqr_formula():
    state = bicycle.initial_state(0.0, 0.0, 0.0, 4.0)
    accel, _ = jax.jit(tracker.tracker_commands)(state, _line_reference(state, 7.0))
    np.testing.assert_allclose(accel, -(10.0 / 11.0) * (4.0 - 7.0), rtol=1e-5)


def test_circle_tracking_stays_within_bound():
    radius, speed = 30.0, 8.0
    start = bicycle.initial_state(radius, 0.0, 0.5 * np.pi, speed,
                                  steer=np.arctan(CFG.vehicle.wheelbase / radius))
    _, history = jax.jit(lambda s: _rollout(s, lambda c: _circle_reference(c, speed, radius),
                                            250))(start)
    radial_error = np.hypot(history.x, history.y) - radius
    assert np.max(np.abs(radial_error)) < 0.3
    np.testing.assert_allclose(history.v[-50:], speed, atol=0.1)
    # It really went around: 250 steps at 8 m/s on r = 30 is 6.7 rad of arc, over one lap.
    angle = np.unwrap(np.arctan2(history.y, history.x))
    assert angle[-1] - angle[0] > 2 * np.pi


def test_stopping_rule_stops_the_car_and_holds_the_wheel():
    start = bicycle.initial_state(0.0, 0.0, 0.0, 0.15, steer=0.1)
    stationary = jnp.zeros((T_REF, 3), jnp.float32)
    accel, steer_rate = jax.jit(tracker.tracker_commands)(start, stationary)
    np.testing.assert_allclose(accel, -0.5 * 0.15, rtol=1e-6)
    assert float(steer_rate) == 0.0
    final, history = jax.jit(lambda s: _rollout(s, lambda c: stationary, 150))(start)
    assert float(final.v) < 0.01 and float(final.v) >= 0.0
    np.testing.assert_allclose(history.steer, 0.1, atol=1e-6)


def test_braking_towards_a_stop_ends_stopped():
    start = bicycle.initial_state(0.0, 0.0, 0.0, 6.0)

    def stop_reference(state):
        # A stop 20 m ahead: decelerate uniformly, then hold.
        t = jnp.arange(T_REF, dtype=jnp.float32) * DT
        remaining = jnp.maximum(20.0 - state.x, 0.0)
        speed0 = jnp.minimum(6.0, jnp.sqrt(2.0 * 1.5 * remaining))
        stop_time = speed0 / 1.5
        travelled = jnp.where(t < stop_time, speed0 * t - 0.75 * t * t, 0.5 * speed0 * stop_time)
        return jnp.stack([state.x + travelled, jnp.zeros_like(t), jnp.zeros_like(t)], axis=-1)

    final, _ = jax.jit(lambda s: _rollout(s, stop_reference, 300))(start)
    assert float(final.v) < 0.05
    assert 18.0 < float(final.x) < 21.5  # lags and the 1 s look-ahead overshoot a little


def test_short_reference_is_rejected():
    state = bicycle.initial_state(0.0, 0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="reference_traj"):
        tracker.tracker_commands(state, jnp.zeros((5, 3)))

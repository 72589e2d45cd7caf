"""The closed-loop metrics against nuplan-devkit's definitions, on constructed 15 s rollouts.

Each test states the value nuPlan gives (by hand, or with scipy's savgol_filter where nuPlan
calls it) and, where the project's earlier definition differed, a second rollout or a check
that tells the two apart. Road: lanes 0 (y = 0) and 1 (y = 3.5), both along +x, half width
1.75 m, x = -50 .. 400; the route is lane 0. T = 151 steps of 0.1 s, N = 3 object slots.
Every metric runs jitted and vmapped over a batch of two rollouts.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import savgol_filter as scipy_savgol

from dtpp_jax.sim import rollout as sim_rollout
from dtpp_jax.sim import scores
from dtpp_jax.sim.metrics import STATIC, VEHICLE, MetricMap, Rollout, comfort_signals
from dtpp_jax.sim.savgol import savgol_filter
from dtpp_jax.config_sim import SimConfig

CFG = SimConfig()
T, N, DT = 151, 3, 0.1
TIME = np.arange(T) * DT
REAR_TO_CENTRE = 1.461
HALF_LENGTH = 5.176 / 2  # ego box centre to front bumper, m
_SCORE = jax.jit(jax.vmap(lambda r: scores.score_rollout(r, cfg=CFG)))
_SIGNALS = jax.jit(jax.vmap(lambda r: comfort_signals(r, cfg=CFG)))


def _road():
    x = np.linspace(-50.0, 400.0, 91)
    lanes = np.stack([np.c_[x, np.zeros_like(x)], np.c_[x, np.full_like(x, 3.5)]])
    return MetricMap(
        lane_centerlines=lanes.astype(np.float32),
        lane_half_widths=np.full((2, 91), 1.75, np.float32),
        lane_valid=np.ones((2, 91), bool), lane_in_intersection=np.zeros((2,), bool),
        drivable_polygons=np.zeros((1, 4, 2), np.float32),
        drivable_polygons_valid=np.zeros((1, 4), bool))


def _ego(centre_x, centre_y=0.0, yaw=0.0, v=None, accel=0.0, yaw_rate=0.0):
    """Ego rows (T, 6) at the rear axle from box-centre positions (T,) or scalars."""
    cx, cy, yaw = (_column(c) for c in (centre_x, centre_y, yaw))
    v = np.gradient(cx, DT) if v is None else v
    cols = [cx - REAR_TO_CENTRE * np.cos(yaw), cy - REAR_TO_CENTRE * np.sin(yaw), yaw, v, accel,
            yaw_rate]
    return np.stack([_column(c) for c in cols], -1).astype(np.float32)


def _column(values):
    """(T,) float64 from a scalar or (T,) array."""
    return np.broadcast_to(np.asarray(values, np.float64), (T,))


def _cruise(speed=10.0):
    return _ego(speed * TIME, v=speed)


def _object(x, y, yaw=0.0, vx=0.0, vy=0.0, length=4.5, width=2.0):
    cols = [_column(c) for c in (x, y, yaw, vx, vy, length, width)]
    return np.stack(cols, -1).astype(np.float32)


def _rollout(ego, objects=(), types=(), valid=None, expert=None, speed_limit=15.0,
             speed_limit_valid=True, route=True):
    tracks = np.zeros((N, T, 7), np.float32)
    kinds, mask = np.zeros((N,), np.int32), np.zeros((N, T), bool)
    for i, (track, kind) in enumerate(zip(objects, types)):
        tracks[i], kinds[i] = track, kind
        mask[i] = True if valid is None else valid[i]
    road = _road()
    return Rollout(
        ego=ego, objects=tracks, object_types=kinds, objects_valid=mask,
        expert=(ego if expert is None else expert)[:, :3].astype(np.float32),
        speed_limit=np.full((T,), speed_limit, np.float32),
        speed_limit_valid=np.broadcast_to(speed_limit_valid, (T,)).copy(),
        route=road.lane_centerlines[0], route_valid=np.full((91,), route, bool),
        map=road).validate()


def _run(first, second):
    """{name: (value (2,), valid (2,))} and scores (2,) of two rollouts as one batch."""
    batch = jax.tree_util.tree_map(lambda *xs: np.stack(xs), first, second)
    results, score = _SCORE(batch)
    return ({name: (np.asarray(r.value), np.asarray(r.valid)) for name, r in results.items()},
            np.asarray(score))


# ------------------------------------------------------------------------------ smoothing


@pytest.mark.parametrize("window,order,deriv",
                         [(8, 2, 0), (15, 2, 1), (5, 2, 1), (5, 3, 2), (8, 2, 1)])
def test_savgol_equals_scipy_interp_mode(window, order, deriv):
    signal = np.random.default_rng(window + deriv).normal(size=(2, T))
    smooth = jax.jit(lambda s: savgol_filter(s, window, order, deriv, DT))
    ours = smooth(jnp.asarray(signal, jnp.float32))
    expected = scipy_savgol(signal, window, order, deriv=deriv, delta=DT, mode="interp", axis=-1)
    np.testing.assert_allclose(ours, expected, atol=2e-4 * max(1.0, np.abs(expected).max()))


def test_even_window_is_centred_between_samples():
    # A ramp is fitted exactly: the centred 8-sample window returns i + 0.5 in the interior,
    # the edge fits return i itself (scipy gives the same).
    ramp = np.arange(T, dtype=np.float32)
    out = np.asarray(savgol_filter(jnp.asarray(ramp), 8, 2))
    np.testing.assert_allclose(out[4:T - 4], ramp[4:T - 4] + 0.5, atol=1e-3)
    np.testing.assert_allclose(out[:4], ramp[:4], atol=1e-3)
    np.testing.assert_allclose(out[-4:], ramp[-4:], atol=1e-3)


# ------------------------------------------------------------------------------ comfort


def _nuplan_comfort(ego):
    """nuPlan's six comfort signals of ego rows (T, 6) with scipy (its closed-loop records)."""
    a, w = ego[:, 4].astype(np.float64), ego[:, 5].astype(np.float64)
    alpha = np.diff(w) / DT
    alpha = np.r_[alpha[:1], alpha]
    lon = scipy_savgol(a + REAR_TO_CENTRE * (w ** 2 + alpha), 8, 2, mode="interp")
    magnitude = scipy_savgol(np.abs(a), 8, 2, mode="interp")
    yaw = np.unwrap(ego[:, 2].astype(np.float64))
    return {"lon_accel": lon, "lat_accel": np.zeros(T),
            "jerk": scipy_savgol(magnitude, 15, 2, deriv=1, delta=DT, mode="interp"),
            "lon_jerk": scipy_savgol(lon, 15, 2, deriv=1, delta=DT, mode="interp"),
            "yaw_rate": scipy_savgol(yaw, 5, 2, deriv=1, delta=DT, mode="interp"),
            "yaw_accel": scipy_savgol(yaw, 5, 3, deriv=2, delta=DT, mode="interp")}


def _brake():
    """15 m/s, then a 1 s brake at -3.65 m/s^2 (t = 5 .. 6 s)."""
    accel = np.where((TIME >= 5.0) & (TIME < 6.0), -3.65, 0.0)
    speed = 15.0 + np.r_[0.0, np.cumsum(accel[:-1] * DT)]
    return _ego(np.r_[0.0, np.cumsum(speed[:-1] * DT)], v=speed, accel=accel)


def _wiggle():
    """20 m/s with the heading swinging 0.2 sin(2 pi 0.25 t) rad (about +-2.5 m sideways)."""
    yaw = 0.2 * np.sin(0.5 * np.pi * TIME)
    yaw_rate = 0.2 * 0.5 * np.pi * np.cos(0.5 * np.pi * TIME)
    centre_x = np.r_[0.0, np.cumsum(20.0 * np.cos(yaw[:-1]) * DT)]
    centre_y = np.r_[0.0, np.cumsum(20.0 * np.sin(yaw[:-1]) * DT)]
    return _ego(centre_x, centre_y, yaw=yaw, v=20.0, yaw_rate=yaw_rate)


def test_brake_and_lane_wiggle_are_comfortable_as_in_nuplan():
    brake, wiggle = _brake(), _wiggle()
    values, _ = _run(_rollout(brake), _rollout(wiggle))
    np.testing.assert_array_equal(values["ego_is_comfortable"][0], [1.0, 1.0])  # nuPlan: both 1
    signals = jax.device_get(_SIGNALS(jax.tree_util.tree_map(
        lambda *xs: np.stack(xs), _rollout(brake), _rollout(wiggle))))
    for b, ego in enumerate((brake, wiggle)):
        for name, expected in _nuplan_comfort(ego).items():
            np.testing.assert_allclose(signals[name][b], expected, atol=2e-3, err_msg=name)
    # The brake's smoothed minimum, -3.992 m/s^2 (scipy), is inside (-4.05, 2.40); an 8-sample
    # window evaluated at its 4th sample instead of its centre dips to -4.106.
    assert -4.05 < signals["lon_accel"][0].min() < -3.98
    # The wiggle's centripetal v * yaw rate peaks at 6.3 m/s^2 (> 4.89), but nuPlan's lateral
    # acceleration is 0 and its jerk |d|a|/dt| is 0 at constant speed.
    assert np.abs(20.0 * wiggle[:, 5]).max() > 4.89
    np.testing.assert_allclose(signals["lat_accel"][1], 0.0)
    np.testing.assert_allclose(signals["jerk"][1], 0.0, atol=1e-4)


def test_steady_turn_adds_the_centre_shift_to_the_longitudinal_acceleration():
    # 8 m/s on a circle at 0.5 rad/s, a = 0: nuPlan's centre acceleration is
    # a + 1.461 (w^2 + alpha) = 1.461 x 0.25 = 0.36525 m/s^2 along x, 0 along y.
    yaw = 0.5 * TIME
    circle = _ego(16.0 * np.sin(yaw), 16.0 * (1 - np.cos(yaw)), yaw=yaw, v=8.0, yaw_rate=0.5)
    harsh = circle.copy()
    harsh[:, 5] = 1.3  # yaw rate column 1.3 rad/s: lon 1.461 x 1.69 = 2.469 > 2.40
    signals = jax.device_get(_SIGNALS(jax.tree_util.tree_map(
        lambda *xs: np.stack(xs), _rollout(circle), _rollout(harsh))))
    np.testing.assert_allclose(signals["lon_accel"][0], 0.36525, atol=1e-4)
    np.testing.assert_allclose(signals["lat_accel"], 0.0)
    assert signals["lon_accel"][1].max() > CFG.metrics.max_lon_accel


# ------------------------------------------------------------------------------ speed limit


def test_speed_limit_divides_by_the_duration_between_first_and_last_sample():
    over = _rollout(_cruise(12.0), speed_limit=11.0)
    no_data = _rollout(_cruise(12.0), speed_limit=11.0, speed_limit_valid=False)
    values, _ = _run(over, no_data)
    # nuPlan: 1 - (151 samples x 1 m/s x 0.1 s) / (2.23 m/s x 15.0 s) = 0.548580.
    np.testing.assert_allclose(values["speed_limit_compliance"][0], [0.548580, 1.0], atol=1e-5)
    np.testing.assert_array_equal(values["speed_limit_compliance"][1], [True, True])


def test_connector_takes_the_largest_limit_of_its_neighbour_lanes():
    # Lanes: 0 (10 m/s) -> 2 (connector, own 5 m/s) -> 1 (15 m/s); 3 (connector, own 8 m/s)
    # follows lane 4 whose limit is unknown; 5 is a connector without neighbours.
    limits = jnp.array([10.0, 15.0, 5.0, 8.0, 0.0, 7.0])
    known = jnp.array([True, True, True, True, False, True])
    successors = jnp.array([[2, -1], [-1, -1], [1, -1], [-1, -1], [3, -1], [-1, -1]], jnp.int32)
    connector = jnp.array([False, False, True, True, False, True])
    limit, valid = jax.jit(sim_rollout.connector_speed_limits)(limits, known, successors, connector)
    np.testing.assert_array_equal(valid, [True, True, True, False, False, False])
    np.testing.assert_allclose(np.where(valid, limit, -1.0), [10.0, 15.0, 15.0, -1.0, -1.0, -1.0])


# ------------------------------------------------------------------------------ driving direction


def _reverse_profile(start_step, steps, per_step):
    """(T,) distance reversed by each step: `per_step` m for `steps` steps from start_step."""
    return per_step * np.clip(np.arange(T) - start_step, 0, steps)


def test_reversing_3_8_m_at_1_9_m_s_is_half_compliant():
    # 20 increments of 0.19 m backwards: 11 of them (1.1 s) make 2.09 m >= 2 m -> 0.5
    # (10 increments, 1.9 m, would pass).
    reversing = (TIME > 3.0) & (TIME <= 5.0)
    ego = _ego(100.0 - _reverse_profile(30, 20, 0.19), v=np.where(reversing, -1.9, 0.0))
    values, _ = _run(_rollout(ego), _rollout(_ego(100.0 - _reverse_profile(30, 10, 0.19), v=0.0)))
    np.testing.assert_array_equal(values["driving_direction_compliance"][0], [0.5, 1.0])


def test_short_windows_at_the_start_count():
    # Reverse 2.5 m in the first 0.5 s, then drive forward at 5 m/s: every full 11-increment
    # window sums to >= 0, the window of increments 0 .. 5 to -2.5 m -> nuPlan 0.5.
    steps = np.arange(T)
    centre_x = 100.0 - 0.5 * np.minimum(steps, 5) + 0.5 * np.maximum(steps - 5, 0)
    ego = _ego(centre_x, v=np.where(steps < 5, -5.0, 5.0))
    values, _ = _run(_rollout(ego), _rollout(_cruise()))
    np.testing.assert_array_equal(values["driving_direction_compliance"][0], [0.5, 1.0])


def test_two_increments_are_zero_on_entering_a_new_lane():
    # Stand in lane 1 at y = 2.0, then reverse 11 x 0.19 m while drifting to y = 1.40: the centre
    # leaves lane 1 (y < 1.75) at the 5th increment; nuPlan zeroes that one and the next, so the
    # worst window is 9 x 0.19 = 1.71 m -> 1.0. The same reverse inside lane 1 is 2.09 m -> 0.5.
    back = _reverse_profile(20, 11, 1.0)  # 0 .. 11 increments done
    across = _ego(100.0 - 0.19 * back, 2.0 - 0.0545 * back, v=0.0)
    within = _ego(100.0 - 0.19 * back, 3.5, v=0.0)
    values, _ = _run(_rollout(across), _rollout(within))
    np.testing.assert_array_equal(values["driving_direction_compliance"][0], [1.0, 0.5])


# ------------------------------------------------------------------------------ progress


def test_frames_outside_the_route_add_no_progress():
    # Expert (and second ego): 150 m along the route. Ego: on the route for 5 s (50 m), then
    # 30 m to the side of it: nuPlan counts 50 m -> ratio 50 / 150.
    expert = _cruise()
    leaves = _ego(10.0 * TIME, np.where(TIME <= 5.0 + 1e-6, 0.0, -30.0), v=10.0)
    values, _ = _run(_rollout(leaves, expert=expert), _rollout(expert, expert=expert))
    np.testing.assert_allclose(values["ego_progress_along_expert_route"][0], [50.0 / 150.0, 1.0],
                               rtol=1e-4)
    np.testing.assert_array_equal(values["ego_is_making_progress"][0], [1.0, 1.0])


def test_unavailable_progress_and_speed_limit_score_one_and_keep_their_weight():
    # A stopped car 5 m ahead of the bumper for one step: TTC 0.5 s -> TTC metric 0.
    # No route (first) / no speed-limit data (second): nuPlan scores that metric 1.0 and
    # keeps its weight: (5 x 1 + 5 x 0 + 4 x 1 + 2 x 1) / 16 = 0.6875.
    ego = _cruise()
    car = _object(10.0 * 3.0 + HALF_LENGTH + 5.0 + 2.25, 0.0)
    only_at_3s = [np.arange(T) == 30]
    no_route = _rollout(ego, [car], [VEHICLE], valid=only_at_3s, route=False)
    no_limits = _rollout(ego, [car], [VEHICLE], valid=only_at_3s, speed_limit_valid=False)
    values, score = _run(no_route, no_limits)
    np.testing.assert_array_equal(values["time_to_collision_within_bound"][0], [0.0, 0.0])
    for name in ("ego_progress_along_expert_route", "ego_is_making_progress",
                 "speed_limit_compliance"):
        np.testing.assert_array_equal(values[name][0], [1.0, 1.0], err_msg=name)
        np.testing.assert_array_equal(values[name][1], [True, True], err_msg=name)
    np.testing.assert_allclose(score, [0.6875, 0.6875], rtol=1e-6)


# ------------------------------------------------------------------------------ TTC


def test_ttc_moves_objects_at_their_speed_along_their_heading():
    # One step (t = 3 s): a car 12 m ahead of the bumper facing the ego (yaw pi) whose logged
    # velocity is (+10, 0). nuPlan moves it at 10 m/s along its heading, towards the ego
    # at 10 m/s: closing 20 m/s -> TTC 0.6 s -> 0. Facing away (yaw 0): never closes -> 1.
    ego = _cruise()
    ahead_x = 10.0 * 3.0 + HALF_LENGTH + 12.0 + 2.25
    only_at_3s = [np.arange(T) == 30]
    facing = _rollout(ego, [_object(ahead_x, 0.0, yaw=np.pi, vx=10.0)], [VEHICLE], valid=only_at_3s)
    away = _rollout(ego, [_object(ahead_x, 0.0, yaw=0.0, vx=10.0)], [VEHICLE], valid=only_at_3s)
    values, _ = _run(facing, away)
    np.testing.assert_array_equal(values["time_to_collision_within_bound"][0], [0.0, 1.0])


def _through_and_brake():
    """Ego at 5 m/s. A car at 10 m/s runs into the ego from behind (t = 1.32 s), through it,
    and from t = 3.6 s (1.7 m ahead of the bumper) goes on at 2 m/s."""
    switch = 36
    x = np.where(np.arange(T) < switch, -10.0 + 10.0 * TIME, -10.0 + 36.0 + 2.0 * (TIME - 3.6))
    vx = np.where(np.arange(T) < switch, 10.0, 2.0)
    return _object(x, 0.0, vx=vx), np.arange(T) < switch


def test_ttc_ignores_an_object_after_its_first_contact():
    ego = _ego(5.0 * TIME + REAR_TO_CENTRE, v=5.0)
    car, first_phase = _through_and_brake()
    same_track = _rollout(ego, [car], [VEHICLE])
    # The slow phase as a second track that never touched the ego before: TTC fails
    # (and the ego then rear-ends it: an at-fault collision).
    two_tracks = _rollout(ego, [car, car], [VEHICLE, VEHICLE], valid=[first_phase, ~first_phase])
    values, _ = _run(same_track, two_tracks)
    np.testing.assert_array_equal(values["no_ego_at_fault_collisions"][0], [1.0, 0.0])
    np.testing.assert_array_equal(values["time_to_collision_within_bound"][0], [1.0, 0.0])


def test_ttc_ahead_angle_is_taken_from_the_rear_axle():
    # One step: a crossing car (yaw pi/2) 6.0 m ahead of the rear axle and 3.2 m to the left:
    # 28.1 deg from the rear axle (ahead, < 30 deg), 35.2 deg from the box centre. Its near
    # edge (y = 0.95) is inside the ego's width; 0.95 m ahead of the bumper at 5 m/s -> TTC
    # 0.2 s -> 0. A 6 m long one 3.8 m to the left (32.3 deg from the rear axle, near edge
    # at y = 0.8) is not ahead, and ignored while the ego keeps its lane -> 1.
    ego = _ego(5.0 * TIME + REAR_TO_CENTRE, v=5.0)
    rear_x = 5.0 * 3.0
    only_at_3s = [np.arange(T) == 30]

    def crossing(lateral, length):
        car = _object(rear_x + 6.0, lateral, yaw=np.pi / 2, length=length)
        return _rollout(ego, [car], [STATIC], valid=only_at_3s)
    values, _ = _run(crossing(3.2, 4.5), crossing(3.8, 6.0))
    np.testing.assert_array_equal(values["time_to_collision_within_bound"][0], [0.0, 1.0])

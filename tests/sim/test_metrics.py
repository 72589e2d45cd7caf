"""nuPlan closed-loop metrics on hand-made rollouts; every call is jitted and vmapped (B = 2)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rollout_builders as rb
from dtpp_jax.sim import scores
from dtpp_jax.sim.metrics import (METRICS, STATIC, VEHICLE, MetricResult, collision_events,
                                  comfort_checks, evaluate_metrics)
from dtpp_jax.config_sim import SimConfig

CFG = SimConfig()
_SCORE = jax.jit(jax.vmap(lambda r: scores.score_rollout(r, cfg=CFG)))
_EVENTS = jax.jit(jax.vmap(lambda r: collision_events(r, cfg=CFG)))
_COMFORT = jax.jit(jax.vmap(lambda r: comfort_checks(r, cfg=CFG)))


def _score_pair(first, second):
    """Metric values {name: (2,)} and scores (2,) of two rollouts run as one batch."""
    results, score = _SCORE(rb.stack([first, second]))
    for name, result in results.items():
        assert result.value.shape == (2,) and result.valid.shape == (2,), name
    return {name: np.asarray(r.value) for name, r in results.items()}, np.asarray(score)


def test_registry_lists_every_metric_and_rejects_unknown_names():
    assert set(scores.MULTIPLIER_METRICS + scores.WEIGHTED_METRICS) == set(METRICS)
    with pytest.raises(KeyError, match="unknown metric"):
        evaluate_metrics(rb.make_rollout(rb.straight_ego()), names=("ego_is_fast",))


def test_clean_cruise_scores_one():
    slower = rb.straight_ego(v=9.0, y=0.3)
    values, score = _score_pair(rb.make_rollout(rb.straight_ego()),
                                rb.make_rollout(slower, expert=slower[:, :3]))
    for name, value in values.items():
        np.testing.assert_allclose(value, 1.0, err_msg=name)
    np.testing.assert_allclose(score, 1.0)


def test_rear_end_by_another_car_is_not_at_fault_and_driving_into_a_stopped_car_is():
    ego = rb.straight_ego(v=5.0)
    follower = rb.moving_object(-10.0, 0.0, 8.0)  # catches up and hits the ego's rear
    rear_end = rb.make_rollout(ego, [follower], [VEHICLE])
    into_stopped = rb.make_rollout(rb.straight_ego(v=8.0), [rb.object_track(40.0, 0.0)], [VEHICLE])
    events = _EVENTS(rb.stack([rear_end, into_stopped]))
    assert np.asarray(events.overlap[0, 0]).sum() > 1  # overlapping over several steps ...
    # ... but counted once.
    np.testing.assert_array_equal(np.asarray(events.first_contact).sum(axis=-1)[:, 0], [1, 1])
    values, _ = _score_pair(rear_end, into_stopped)
    np.testing.assert_array_equal(values["no_ego_at_fault_collisions"], [1.0, 0.0])
    np.testing.assert_array_equal(values["time_to_collision_within_bound"], [1.0, 0.0])


def test_a_stopped_ego_is_never_at_fault():
    stopped = rb.straight_ego(v=0.0)
    oncoming = rb.moving_object(30.0, 0.0, -6.0, yaw=np.pi)  # drives into the ego's front
    static_hit = rb.object_track(3.0, 0.0, length=0.5, width=0.5)  # already touching the bumper
    values, _ = _score_pair(rb.make_rollout(stopped, [oncoming], [VEHICLE]),
                            rb.make_rollout(stopped, [static_hit], [STATIC]))
    np.testing.assert_array_equal(values["no_ego_at_fault_collisions"], [1.0, 1.0])
    np.testing.assert_array_equal(values["time_to_collision_within_bound"], [1.0, 1.0])


def test_static_objects_cost_half_each():
    ego = rb.straight_ego(v=8.0)
    cone = lambda x: rb.object_track(x, 0.0, length=0.5, width=0.5)  # noqa: E731
    values, score = _score_pair(rb.make_rollout(ego, [cone(30.0)], [STATIC]),
                                rb.make_rollout(ego, [cone(30.0), cone(50.0)], [STATIC, STATIC]))
    np.testing.assert_array_equal(values["no_ego_at_fault_collisions"], [0.5, 0.0])
    assert score[1] == 0.0 and 0.0 < score[0] <= 0.5


def _side_swipe(ego_y):
    """A car coming from the left into the ego's side while keeping pace with it."""
    ego = rb.straight_ego(v=5.0, y=ego_y)
    car = rb.moving_object(1.461, ego_y + 3.6, 5.0, -1.0)
    return rb.make_rollout(ego, [car], [VEHICLE])


def test_lateral_hit_is_at_fault_only_when_the_ego_straddles_two_lanes():
    in_lane, straddling = _side_swipe(0.0), _side_swipe(1.75)
    events = _EVENTS(rb.stack([in_lane, straddling]))
    assert np.all(np.asarray(events.first_contact).sum(axis=(1, 2)) == 1)
    values, _ = _score_pair(in_lane, straddling)
    np.testing.assert_array_equal(values["no_ego_at_fault_collisions"], [1.0, 0.0])


def test_swerve_off_the_road_fails_drivable_area_unless_a_polygon_covers_it():
    swerve_y = -4.0 * np.clip((rb.TIME - 2.0) / 3.0, 0.0, 1.0)
    ego = rb.ego_from_xy(10.0 * rb.TIME, swerve_y)
    lot = np.array([[-50.0, -8.0], [250.0, -8.0], [250.0, 0.0], [-50.0, 0.0]], np.float32)
    values, _ = _score_pair(rb.make_rollout(ego), rb.make_rollout(ego, lane_map=rb.road_map(lot)))
    np.testing.assert_array_equal(values["drivable_area_compliance"], [0.0, 1.0])


def test_drivable_margin_is_0_3_m():
    # Corners 0.2 m and 0.4 m beyond the lane edge (half width 1.75, ego half width 1.1485).
    inside = rb.make_rollout(rb.straight_ego(y=-(1.75 + 0.2 - 1.1485)))
    outside = rb.make_rollout(rb.straight_ego(y=-(1.75 + 0.4 - 1.1485)))
    values, _ = _score_pair(inside, outside)
    np.testing.assert_array_equal(values["drivable_area_compliance"], [1.0, 0.0])


def _reversing(distance):
    """Stand, reverse `distance` metres in exactly 1 s (t = 2..3 s), stand."""
    x = 50.0 - distance * np.clip(rb.TIME - 2.0, 0.0, 1.0)
    ego = rb.straight_ego(v=0.0)
    ego[:, 0] = x
    ego[:, 3] = np.where((rb.TIME >= 2.0) & (rb.TIME < 3.0), -distance, 0.0)
    return rb.make_rollout(ego)


def test_reversing_3_m_gives_half_and_7_m_gives_zero():
    values, _ = _score_pair(_reversing(3.0), _reversing(7.0))
    np.testing.assert_array_equal(values["driving_direction_compliance"], [0.5, 0.0])


def test_wrong_way_driving_in_the_opposite_lane():
    values, _ = _score_pair(rb.make_rollout(rb.straight_ego(v=5.0, y=3.5)),
                            rb.make_rollout(rb.straight_ego(v=8.0, y=3.5)))
    np.testing.assert_array_equal(values["driving_direction_compliance"], [0.5, 0.0])


def test_progress_ratio_and_making_progress():
    expert_progress = 10.0 * (rb.T - 1) * rb.DT  # the default expert drives 10 m/s
    values, _ = _score_pair(rb.make_rollout(rb.straight_ego(v=5.0)),
                            rb.make_rollout(rb.straight_ego(v=0.0)))
    np.testing.assert_allclose(values["ego_progress_along_expert_route"],
                               [0.5, 2.0 / expert_progress], rtol=1e-5)
    np.testing.assert_array_equal(values["ego_is_making_progress"], [1.0, 0.0])
    reverse = rb.straight_ego(v=0.0)
    reverse[:, 0] = -5.0 * rb.TIME / rb.TIME[-1]
    slow_expert = rb.straight_ego(v=0.1)[:, :3]  # expert moves < 2 m: both clamp to 2 m
    values, _ = _score_pair(rb.make_rollout(reverse),
                            rb.make_rollout(rb.straight_ego(v=0.0), expert=slow_expert))
    np.testing.assert_allclose(values["ego_progress_along_expert_route"], [0.0, 1.0])


def test_ttc_fails_for_a_fast_approach_to_a_stopped_car_and_passes_for_one_behind():
    braking = rb.straight_ego(v=10.0, accel=-5.0)  # stops after ~10 m
    front = braking[-1, 0] + 1.461 + 5.176 / 2
    stopped_car = rb.object_track(front + 0.5 + 2.25, 0.0)
    near_miss = rb.make_rollout(braking, [stopped_car], [VEHICLE])
    ego = rb.straight_ego(v=5.0)
    tailgater = rb.moving_object(1.461 - 2.588 - 2.25 - 33.0, 0.0, 9.0)  # 33 m behind, closing 4 m/s
    behind = rb.make_rollout(ego, [tailgater], [VEHICLE])
    values, _ = _score_pair(near_miss, behind)
    np.testing.assert_array_equal(values["no_ego_at_fault_collisions"], [1.0, 1.0])
    np.testing.assert_array_equal(values["time_to_collision_within_bound"], [0.0, 1.0])


def test_speed_limit_compliance_formula():
    over = rb.make_rollout(rb.straight_ego(v=12.0), speed_limit=10.0)
    half_known = rb.make_rollout(rb.straight_ego(v=12.0), speed_limit=11.0,
                                 speed_limit_valid=rb.TIME < 4.0)
    values, _ = _score_pair(over, half_known)
    excess_seconds = 1.0 * np.sum(rb.TIME < 4.0) * rb.DT
    duration = (rb.T - 1) * rb.DT  # nuPlan: last minus first timestamp
    np.testing.assert_allclose(values["speed_limit_compliance"],
                               [1 - 2.0 * rb.T * rb.DT / (2.23 * duration),
                                1 - excess_seconds / (2.23 * duration)], rtol=1e-5)


def test_harsh_brake_fails_comfort_while_gentle_driving_passes():
    harsh = rb.make_rollout(rb.straight_ego(v=15.0, accel=-6.0))
    gentle = rb.make_rollout(rb.straight_ego(v=10.0, accel=-1.0))
    values, _ = _score_pair(harsh, gentle)
    np.testing.assert_array_equal(values["ego_is_comfortable"], [0.0, 1.0])
    checks = _COMFORT(rb.stack([harsh, gentle]))
    assert not bool(checks["lon_accel"][0]) and bool(checks["lon_accel"][1])


def test_fast_turning_fails_the_yaw_rate_bound():
    def circle(rate, radius):
        yaw = rate * rb.TIME
        rows = np.stack([radius * np.sin(yaw), radius * (1 - np.cos(yaw)), yaw,
                         np.full(rb.T, rate * radius), np.zeros(rb.T), np.full(rb.T, rate)], -1)
        return rb.make_rollout(rows.astype(np.float32))
    checks = _COMFORT(rb.stack([circle(1.2, 1.5), circle(0.5, 4.0)]))
    np.testing.assert_array_equal(np.asarray(checks["yaw_rate"]), [False, True])
    np.testing.assert_array_equal(np.asarray(checks["lat_accel"]), [True, True])


def test_aggregate_score_formula_by_hand():
    def result(value, valid=True):
        return MetricResult(value=jnp.float32(value), valid=jnp.array(valid))
    results = {"no_ego_at_fault_collisions": result(1.0), "drivable_area_compliance": result(1.0),
               "driving_direction_compliance": result(0.5), "ego_is_making_progress": result(1.0),
               "ego_progress_along_expert_route": result(0.8),
               "time_to_collision_within_bound": result(1.0),
               "speed_limit_compliance": result(0.9), "ego_is_comfortable": result(0.0)}
    score = jax.jit(lambda r: scores.closed_loop_score(r, cfg=CFG))
    np.testing.assert_allclose(score(results), 0.5 * (5 * 0.8 + 5 * 1.0 + 4 * 0.9 + 2 * 0.0) / 16,
                               rtol=1e-6)
    results["speed_limit_compliance"] = result(0.0, valid=False)  # renormalised without it
    results["driving_direction_compliance"] = result(0.0, valid=False)  # invalid multiplier = 1
    np.testing.assert_allclose(score(results), (5 * 0.8 + 5 * 1.0) / 12, rtol=1e-6)
    del results["ego_is_comfortable"]
    with pytest.raises(KeyError, match="ego_is_comfortable"):
        scores.closed_loop_score(results)


def test_validate_names_the_bad_field():
    good = rb.make_rollout(rb.straight_ego())
    bad_ego = good.replace(ego=np.where(np.arange(6) == 3, np.nan, good.ego).astype(np.float32))
    with pytest.raises(ValueError, match="'ego'.*NaN"):
        bad_ego.validate()
    with pytest.raises(ValueError, match="'objects_valid'.*shape"):
        good.replace(objects_valid=good.objects_valid[:, :5]).validate()

"""The safe fallback plan (brake to a stop along a path) and the closed-loop switching term."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtpp_jax.config import PlannerConfig
from dtpp_jax.planner import expand_tree
from dtpp_jax.planner.fallback import braking_distance, stopping_plan
from dtpp_jax.planner.tree import switching_penalty

from planner_helpers import arc_path, pad_paths, synthetic_paths

SPACING = 0.1
stop_jit = jax.jit(stopping_plan, static_argnames=("steps", "decel", "spacing", "dt"))


def test_braking_distance_matches_the_closed_form():
    s = np.asarray(braking_distance(8.0, 80, decel=2.0))
    t = np.arange(1, 81) * 0.1
    expected = np.where(t < 4.0, 8.0 * t - t ** 2, 16.0)  # stops after 4 s, 16 m
    np.testing.assert_allclose(s, expected, atol=1e-4)
    assert np.all(np.diff(s) >= -1e-6)
    np.testing.assert_allclose(np.asarray(braking_distance(-1.0, 5, decel=2.0)), 0.0)


def test_stopping_plan_follows_the_path_and_stops():
    # Left arc of radius 20 m from 5 m on: the stopped pose lies on it, 25 m along.
    path = arc_path(5.0, 20.0, 1.0, 100.0)
    paths, valid = pad_paths([path])
    plan = np.asarray(stop_jit(paths, valid, 10.0, steps=80, decel=2.0, spacing=SPACING))
    assert plan.shape == (80, 3) and np.all(np.isfinite(plan))
    s_end = 10.0 ** 2 / (2 * 2.0)
    arc = s_end - 5.0
    np.testing.assert_allclose(plan[-1], [5.0 + 20.0 * np.sin(arc / 20.0),
                                          20.0 * (1 - np.cos(arc / 20.0)), arc / 20.0], atol=2e-2)
    np.testing.assert_allclose(plan[-10:], np.broadcast_to(plan[-1], (10, 3)), atol=1e-6)
    # Every pose lies on the path (between two of its 0.1 m samples).
    gap = np.linalg.norm(plan[:, None, :2] - path[None, :, :2], axis=-1).min(axis=1)
    assert gap.max() < 0.5 * SPACING + 1e-3


def test_stopping_plan_picks_the_requested_usable_path_else_the_first_usable():
    paths, valid = synthetic_paths()
    left = np.asarray(stop_jit(paths, valid, 12.0, steps=80, decel=2.0, spacing=SPACING,
                               path_index=jnp.int32(1)))
    assert left[-1, 1] > 1.0  # path 1 turns left after 20 m (36 m braking distance)
    valid = valid.copy()
    valid[1] = False
    fallback = np.asarray(stop_jit(paths, valid, 12.0, steps=80, decel=2.0, spacing=SPACING,
                                   path_index=jnp.int32(1)))
    first = np.asarray(stop_jit(paths, valid, 12.0, steps=80, decel=2.0, spacing=SPACING))
    np.testing.assert_allclose(fallback, first)
    np.testing.assert_allclose(first[:, 1], 0.0, atol=1e-5)  # path 0 runs straight for 200 m


def test_stopping_plan_without_any_path_brakes_straight_ahead():
    paths, valid = synthetic_paths()
    plan = np.asarray(stop_jit(paths, np.zeros_like(valid), 6.0, steps=80, decel=3.0,
                               spacing=SPACING))
    np.testing.assert_allclose(plan[:, 0], np.asarray(braking_distance(6.0, 80, decel=3.0)),
                               atol=1e-6)
    np.testing.assert_allclose(plan[:, 1:], 0.0)


def test_stopping_plan_rejects_a_non_positive_deceleration():
    paths, valid = synthetic_paths()
    with pytest.raises(ValueError, match="decel"):
        stopping_plan(paths, valid, 5.0, steps=80, decel=0.0, spacing=SPACING)


def test_switching_penalty_is_the_mean_distance_to_the_shifted_previous_plan():
    t = np.arange(1, 81) * 0.1
    previous = np.stack([10.0 * t - 1.0, np.zeros(80), np.zeros(80)], -1)  # one step older
    same = np.stack([10.0 * t - 2.0, 0 * t, 0 * t, 0 * t, 0 * t, 0 * t], -1)[:30]
    shifted = same.copy()
    shifted[:, 1] = 1.5
    traj = jnp.asarray(np.stack([same, shifted]), jnp.float32)
    # previous[k + 1] = 10 (k + 2) 0.1 - 1 = 10 (k + 1) 0.1 = same[k] + 2: a 2 m gap.
    penalty = np.asarray(switching_penalty(traj, previous, jnp.bool_(True)))
    np.testing.assert_allclose(penalty, [2.0, 2.5], atol=1e-5)
    np.testing.assert_allclose(np.asarray(switching_penalty(traj, previous, jnp.bool_(False))),
                               0.0)


def _speed_score(traj, valid):
    """Prefers 8 m/s; equal for branches on different paths at the same speed."""
    error = jnp.abs(jnp.mean(traj[..., 3], axis=-1) - 8.0)
    return jnp.where(valid, -error, -jnp.inf), None


def _plan_with(cfg, previous, previous_valid):
    paths, valid = synthetic_paths(lengths=(150.0, 150.0, 150.0))
    fn = jax.jit(lambda prev, ok: expand_tree(
        _speed_score, _speed_score, paths, valid, 8.0, 0.0, 15.0, cfg=cfg,
        previous_plan=prev, previous_valid=ok))
    return jax.tree_util.tree_map(np.asarray, fn(previous, previous_valid))


def test_switching_term_keeps_the_branch_of_the_previous_plan():
    base = _plan_with(PlannerConfig(), jnp.zeros((80, 3)), jnp.bool_(True))
    # Without the term the ties between paths go to path 0 (straight); the previous plan
    # here is the right-turn path's branch, so with the term that branch wins.
    paths, valid = synthetic_paths(lengths=(150.0, 150.0, 150.0))
    t = np.arange(0, 81) * 0.1
    along = np.clip(np.round(8.0 * t / SPACING).astype(int), 0, valid[2].sum() - 1)
    previous = paths[2, along[:-1], :3]  # 8 m/s along path 2, one step older
    cfg = dataclasses.replace(PlannerConfig(), switching_weight=1.0)
    kept = _plan_with(cfg, previous, jnp.bool_(True))
    # (The 3 s nodes of paths 0 and 2 end within the de-duplication distance: the leaf
    # carries the choice.)
    assert base.second_stage.path_index[base.best_child] != 2
    assert kept.second_stage.path_index[kept.best_child] == 2
    gap = lambda plan: np.linalg.norm(plan[:79, :2] - previous[1:, :2], axis=-1).mean()  # noqa
    assert gap(kept.plan) < gap(base.plan) - 1.0
    # Switched off by previous_valid, the choice is the base one.
    off = _plan_with(cfg, previous, jnp.bool_(False))
    np.testing.assert_array_equal(off.plan, base.plan)


def test_switching_weight_zero_does_not_change_the_tree():
    paths, valid = synthetic_paths()
    fn = jax.jit(lambda prev: expand_tree(_speed_score, _speed_score, paths, valid, 8.0, 0.0,
                                          15.0, cfg=PlannerConfig(), previous_plan=prev,
                                          previous_valid=jnp.bool_(True)))
    with_previous = jax.tree_util.tree_map(np.asarray, fn(jnp.ones((80, 3))))
    without = jax.tree_util.tree_map(np.asarray, jax.jit(lambda: expand_tree(
        _speed_score, _speed_score, paths, valid, 8.0, 0.0, 15.0, cfg=PlannerConfig()))())
    for a, b in zip(jax.tree_util.tree_leaves(with_previous), jax.tree_util.tree_leaves(without)):
        np.testing.assert_array_equal(a, b)

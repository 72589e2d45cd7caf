"""expand_tree end to end with an analytic scorer, jitted and vmapped over scenes."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtpp_jax.config import PlannerConfig
from dtpp_jax.planner import NO_CHILD, expand_tree, first_stage_branches, masked_top_k

from planner_helpers import arc_path, pad_paths, synthetic_paths

TRACES = []


def prefer_8_mps(traj, valid):
    """Analytic score: mean speed near 8 m/s, small comfort term; -inf for invalid branches."""
    TRACES.append(traj.shape)  # runs once per trace, not per call
    speed_error = jnp.abs(jnp.mean(traj[..., 3], axis=-1) - 8.0)
    comfort = jnp.mean(jnp.abs(traj[..., 4]), axis=-1)
    scores = -speed_error - 0.1 * comfort
    return jnp.where(valid, scores, -jnp.inf), {"speed_error": speed_error}


def make_planner(cfg, prune=True):
    def plan_one(paths, paths_valid, v0, a0, limit, key):
        return expand_tree(prefer_8_mps, prefer_8_mps, paths, paths_valid, v0, a0, limit,
                           cfg=cfg, key=key, prune=prune)

    return jax.jit(jax.vmap(plan_one))


def two_scenes(shift=0.0):
    paths_a, valid_a = synthetic_paths()
    paths_b, valid_b = synthetic_paths(lengths=(140.0, 100.0, 60.0))
    valid_b[2] = False  # scene 2 has only two paths
    paths = np.stack([paths_a, paths_b])
    paths[..., 1] += np.float32(shift)
    return (paths, np.stack([valid_a, valid_b]), np.array([6.0, 11.0], np.float32),
            np.array([0.0, 0.5], np.float32), np.array([15.0, 13.0], np.float32),
            jax.random.split(jax.random.PRNGKey(0), 2))


@pytest.fixture(scope="module")
def deterministic_planner():
    return make_planner(PlannerConfig())


@pytest.fixture(scope="module")
def gumbel_planner():
    return make_planner(dataclasses.replace(PlannerConfig(), child_selection="gumbel"))


def _np(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def _on_a_path(points, paths, valid):
    """Distance (m) of each (x, y) point to the nearest valid sample of any path."""
    flat = paths[valid][:, :2]
    return np.min(np.linalg.norm(points[:, None, :] - flat[None], axis=-1), axis=1)


def test_expand_tree_plans_consistently(deterministic_planner):
    inputs = two_scenes()
    out = _np(deterministic_planner(*inputs))
    paths, valid = inputs[0], inputs[1]
    assert out.first_stage.traj.shape == (2, 30, 30, 6)
    assert out.second_stage.traj.shape == (2, 30, 80, 6)
    assert out.plan.shape == (2, 80, 3) and out.kept_index.shape == (2, 5)
    assert np.all(np.isfinite(out.plan)) and out.plan_complete.all()
    assert out.first_aux["speed_error"].shape == (2, 30)
    for b in range(2):
        assert _on_a_path(out.plan[b, :, :2], paths[b], valid[b]).max() < 1e-5
        np.testing.assert_array_equal(out.plan[b],
                                      out.second_stage.traj[b, out.best_child[b], :, :3])
        np.testing.assert_array_equal(out.plan[b, :30],
                                      out.first_stage.traj[b, out.best_first_stage[b], :, :3])
        # Pruning kept the best valid stage-1 nodes.
        index, kept = masked_top_k(out.first_scores[b], out.first_stage.valid[b], 5)
        np.testing.assert_array_equal(out.kept_index[b], np.asarray(index))
        np.testing.assert_array_equal(out.kept_valid[b], np.asarray(kept))
        # Every leaf continues its kept parent.
        leaves = out.second_stage
        for m in np.flatnonzero(leaves.valid[b]):
            parent_row = out.kept_index[b, leaves.parent[b, m]]
            assert out.kept_valid[b, leaves.parent[b, m]]
            np.testing.assert_array_equal(leaves.traj[b, m, :30],
                                          out.first_stage.traj[b, parent_row])
        # Brute force over (kept node, leaf) pairs: the chosen pair has the best value.
        pair_values = [out.first_scores[b, out.kept_index[b, leaves.parent[b, m]]]
                       + out.second_scores[b, m] for m in np.flatnonzero(leaves.valid[b])]
        assert leaves.parent[b, out.best_child[b]] == out.best_node[b]
        chosen = (out.first_scores[b, out.best_first_stage[b]]
                  + out.second_scores[b, out.best_child[b]])
        assert chosen == max(pair_values)
    # Round robin: every kept node with children keeps at least one.
    assert out.second_stage.valid.sum(axis=1).min() >= 5
    # The plan's mean speed is close to the 8 m/s the scorer prefers.
    best_speed = np.mean(out.second_stage.traj[np.arange(2), out.best_child, :, 3], axis=-1)
    np.testing.assert_allclose(best_speed, 8.0, atol=1.0)


def test_expand_tree_compiles_once_and_is_deterministic(deterministic_planner):
    first = _np(deterministic_planner(*two_scenes()))
    traces = len(TRACES)
    again = _np(deterministic_planner(*two_scenes()))
    shifted_inputs = two_scenes(shift=0.5)
    shifted = _np(deterministic_planner(*shifted_inputs[:2], shifted_inputs[2] + 1.0,
                                        *shifted_inputs[3:]))
    assert len(TRACES) == traces  # new data of the same shapes: no retrace
    jax.tree_util.tree_map(np.testing.assert_array_equal, first, again)
    assert not np.array_equal(first.plan, shifted.plan)
    assert np.all(np.isfinite(shifted.plan))


def test_gumbel_selection_depends_on_the_key_and_stays_valid(deterministic_planner,
                                                              gumbel_planner):
    inputs = two_scenes()
    reference = _np(deterministic_planner(*inputs))
    outs = [_np(gumbel_planner(*inputs[:-1], jax.random.split(jax.random.PRNGKey(s), 2)))
            for s in range(3)]
    repeat = _np(gumbel_planner(*inputs[:-1], jax.random.split(jax.random.PRNGKey(0), 2)))
    jax.tree_util.tree_map(np.testing.assert_array_equal, outs[0], repeat)
    selections = [o.second_stage.traj.tobytes() for o in outs]
    assert len(set(selections)) > 1
    for out in outs:
        # Same number of leaves (min(M, pool size)); all of them lie on the paths.
        np.testing.assert_array_equal(out.second_stage.valid.sum(axis=1),
                                      reference.second_stage.valid.sum(axis=1))
        assert out.plan_complete.all() and np.all(np.isfinite(out.plan))
        for b in range(2):
            ends = out.second_stage.traj[b][out.second_stage.valid[b]][:, -1, :2]
            assert _on_a_path(ends, inputs[0][b], inputs[1][b]).max() < 1e-5


def test_gumbel_without_key_raises():
    cfg = dataclasses.replace(PlannerConfig(), child_selection="gumbel")
    paths, valid = synthetic_paths()
    with pytest.raises(ValueError, match="needs a PRNG"):
        jax.jit(lambda p, v: expand_tree(prefer_8_mps, prefer_8_mps, p, v, 5.0, 0.0, 15.0,
                                         cfg=cfg))(paths, valid)


@pytest.mark.slow
def test_no_pruning_keeps_every_stage1_node():
    inputs = two_scenes()
    # Budgets that hold every child, so the DP of the unpruned tree sees a superset of pairs.
    unpruned_cfg = dataclasses.replace(PlannerConfig(), max_branches=30 * 15)
    out = _np(make_planner(unpruned_cfg, prune=False)(*inputs))
    assert out.kept_index.shape == (2, 30) and out.second_stage.traj.shape == (2, 450, 80, 6)
    np.testing.assert_array_equal(out.kept_valid.sum(axis=1), out.first_stage.valid.sum(axis=1))
    assert out.plan_complete.all()
    pruned = _np(make_planner(dataclasses.replace(PlannerConfig(), max_branches=5 * 15))(*inputs))
    best = lambda o: o.node_values[np.arange(2), o.best_node]
    assert np.all(best(out) >= best(pruned))


def test_fallback_when_no_leaf_survives(deterministic_planner):
    # One 26 m path and 14 m/s: only the slowest node fits, and none of its children do.
    short, short_valid = pad_paths([arc_path(100.0, 50.0, 1.0, 26.0)])
    inputs = list(two_scenes())
    inputs[0] = inputs[0].copy()
    inputs[1] = inputs[1].copy()
    inputs[0][1], inputs[1][1] = short, short_valid
    inputs[2] = np.array([6.0, 14.0], np.float32)
    inputs[3] = np.array([0.0, 0.0], np.float32)
    out = _np(deterministic_planner(*inputs))
    assert out.plan_complete[0] and not out.plan_complete[1]
    assert out.best_child[1] == NO_CHILD and out.first_stage.valid[1].sum() >= 1
    node = out.first_stage.traj[1, out.best_first_stage[1], :, :3]
    np.testing.assert_array_equal(out.plan[1, :30], node)
    np.testing.assert_array_equal(out.plan[1, 30:], np.broadcast_to(node[-1], (50, 3)))


def test_gradients_flow_from_the_tree_value_to_scorer_parameters():
    paths, valid = synthetic_paths()

    def chosen_value(weights):
        def score(traj, mask):
            error = jnp.abs(jnp.mean(traj[..., 3], axis=-1) - 8.0)
            comfort = jnp.mean(jnp.abs(traj[..., 4]), axis=-1)
            return jnp.where(mask, -weights[0] * error - weights[1] * comfort, -1e9), None

        out = expand_tree(score, score, paths, valid, 6.0, 0.0, 15.0, cfg=PlannerConfig())
        return out.node_values[out.best_node]

    weights = jnp.asarray([1.0, 0.1])
    value, grad = jax.jit(jax.value_and_grad(chosen_value))(weights)
    # The value is linear in the weights for a fixed choice: grad . w == value.
    assert np.all(np.isfinite(np.asarray(grad))) and np.all(np.asarray(grad) <= 0)
    np.testing.assert_allclose(float(jnp.dot(grad, weights)), float(value), rtol=1e-5)
    eps = 1e-3
    value_fn = jax.jit(chosen_value)
    finite_diff = (value_fn(weights + jnp.asarray([eps, 0.0]))
                   - value_fn(weights - jnp.asarray([eps, 0.0]))) / (2 * eps)
    np.testing.assert_allclose(float(finite_diff), float(grad[0]), rtol=1e-2, atol=1e-4)


def test_precomputed_first_stage_and_forced_node():
    paths, valid = synthetic_paths()
    cfg = PlannerConfig()

    @jax.jit
    def run(node, enabled):
        first = first_stage_branches(paths, valid, 6.0, 0.0, 15.0, cfg=cfg)
        return expand_tree(prefer_8_mps, prefer_8_mps, paths, valid, 6.0, 0.0, 15.0, cfg=cfg,
                           first=first, force_keep=(node, enabled))

    free = _np(run(0, False))
    worst = int(np.argmin(np.where(free.first_stage.valid, free.first_scores, np.inf)))
    assert worst not in free.kept_index
    forced = _np(run(worst, True))
    assert forced.kept_index[-1] == worst and forced.kept_valid.all()
    np.testing.assert_array_equal(forced.kept_index[:-1], free.kept_index[:-1])
    # The forced node gets children in the stage-2 budget (round robin).
    assert np.any(forced.second_stage.valid & (forced.second_stage.parent == 4))
    assert np.all(np.isfinite(forced.plan))

"""Masked top-k pruning and the stage-2 child budget."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtpp_jax.config import PlannerConfig
from dtpp_jax.planner import Branches, force_keep, masked_top_k, select_children, spread_order


def python_top_k(scores, valid, k):
    best = sorted(np.flatnonzero(valid), key=lambda i: (-scores[i], i))[:k]
    return best


@pytest.mark.parametrize("k", [5, 30, 34])
def test_masked_top_k_keeps_exactly_the_best_valid(k):
    rng = np.random.default_rng(k)
    batch, count = 64, 30
    scores = rng.normal(size=(batch, count)).astype(np.float32)
    scores[:, ::7] = scores[:, 1:2]  # ties
    # Valid counts from 0 to 30, so many rows have fewer valid entries than k.
    valid = rng.uniform(size=(batch, count)) < np.linspace(0, 1, batch)[:, None]
    valid[0] = False
    valid[1, :3] = True
    valid[1, 3:] = False
    index, kept = jax.jit(jax.vmap(lambda s, v: masked_top_k(s, v, k)))(scores, valid)
    index, kept = np.asarray(index), np.asarray(kept)
    assert index.shape == kept.shape == (batch, k)
    for b in range(batch):
        expected = python_top_k(scores[b], valid[b], k)
        np.testing.assert_array_equal(index[b, : len(expected)], expected)
        np.testing.assert_array_equal(kept[b], np.arange(k) < len(expected))
        assert np.all(valid[b, index[b][kept[b]]])


def test_masked_top_k_nan_ranks_last_and_gradients_skip_indices():
    scores = jnp.asarray([0.5, jnp.nan, 2.0, -1.0, 3.0])
    valid = jnp.asarray([True, True, True, True, False])
    index, kept = masked_top_k(scores, valid, 4)
    np.testing.assert_array_equal(np.asarray(index), [2, 0, 3, 1])
    assert np.asarray(kept).all()

    def kept_sum(s):
        i, ok = masked_top_k(s, valid, 2)
        return jnp.sum(jnp.where(ok, s[i], 0.0))

    grad = jax.jit(jax.grad(kept_sum))(jnp.asarray([0.5, 0.1, 2.0, -1.0, 3.0]))
    np.testing.assert_array_equal(np.asarray(grad), [1.0, 0.0, 1.0, 0.0, 0.0])


def test_masked_top_k_bad_input_raises():
    with pytest.raises(ValueError, match="expected \\(M,\\)"):
        masked_top_k(jnp.zeros((3, 2)), jnp.ones((3, 2), bool), 2)
    with pytest.raises(ValueError, match="k = 0"):
        masked_top_k(jnp.zeros(3), jnp.ones(3, bool), 0)


def test_spread_order_is_a_permutation_starting_in_the_middle():
    for n in range(1, 16):
        order = spread_order(n)
        assert sorted(order) == list(range(n)) and order[0] == n // 2
    assert spread_order(5) == (2, 0, 4, 1, 3)


def random_pool(rng, num_parents=5, num_paths=3, num_speeds=5, steps=4):
    shape = (num_parents, num_paths * num_speeds)
    valid = rng.uniform(size=shape) < rng.uniform(0.0, 1.0, (num_parents, 1))
    traj = rng.normal(size=shape + (steps, 6)).astype(np.float32)
    return Branches(
        traj=np.where(valid[..., None, None], traj, 0.0), valid=valid,
        path_index=np.broadcast_to(np.repeat(np.arange(num_paths), num_speeds), shape),
        end_index=rng.integers(0, 100, shape), target_speed=rng.uniform(0, 15, shape),
        parent=np.broadcast_to(np.arange(num_parents)[:, None], shape))


def python_round_robin(valid, num_speeds, budget):
    """The documented deterministic rule, written as loops."""
    num_parents, num_children = valid.shape
    num_paths = num_children // num_speeds
    within = [p * num_speeds + j for j in spread_order(num_speeds)
              for p in range(num_paths)]  # speed in spread order, then path
    queues = [[c for c in within if valid[k, c]] for k in range(num_parents)]
    chosen = []
    for rank in range(num_children):
        for k in range(num_parents):
            if rank < len(queues[k]) and len(chosen) < budget:
                chosen.append((k, queues[k][rank]))
    return chosen


@pytest.mark.parametrize("budget", [4, 30, 80])
def test_deterministic_selection_is_round_robin(budget):
    rng = np.random.default_rng(budget)
    cfg = dataclasses.replace(PlannerConfig(), max_branches=budget)
    select = jax.jit(jax.vmap(lambda pool: select_children(pool, cfg=cfg)))
    pools = [random_pool(rng) for _ in range(16)]
    stacked = jax.tree_util.tree_map(lambda *x: np.stack(x), *pools)
    picked = jax.tree_util.tree_map(np.asarray, select(stacked))
    assert picked.traj.shape == (16, budget, 4, 6)
    for b, pool in enumerate(pools):
        expected = python_round_robin(pool.valid, 5, budget)
        count = len(expected)
        np.testing.assert_array_equal(picked.valid[b], np.arange(budget) < count)
        chosen = [(int(k), int(c)) for k, c in zip(picked.parent[b][:count],
                                                     _child_slot(picked, pool, b, count))]
        assert chosen == expected
        np.testing.assert_array_equal(picked.traj[b][count:], 0.0)


def _child_slot(picked, pool, b, count):
    """Recover the pool column of each picked branch from its (unique) trajectory."""
    slots = []
    for k, traj in zip(picked.parent[b][:count], picked.traj[b][:count]):
        match = np.flatnonzero(np.all(pool.traj[k] == traj, axis=(1, 2)) & pool.valid[k])
        assert len(match) == 1
        slots.append(match[0])
    return slots


def test_gumbel_selection_is_a_valid_random_subset():
    rng = np.random.default_rng(7)
    pool = random_pool(rng)
    pool = pool.replace(valid=pool.valid | (rng.uniform(size=pool.valid.shape) < 0.6))
    pool = pool.replace(traj=np.where(pool.valid[..., None, None], np.abs(pool.traj) + 1, 0.0))
    cfg = dataclasses.replace(PlannerConfig(), child_selection="gumbel", max_branches=12)
    select = jax.jit(lambda key: select_children(pool, cfg=cfg, key=key))
    total = int(pool.valid.sum())
    assert total > 12
    subsets = []
    for seed in range(6):
        picked = jax.tree_util.tree_map(np.asarray, select(jax.random.PRNGKey(seed)))
        assert picked.valid.all()
        keys = {(int(k), picked.traj[i].tobytes()) for i, k in enumerate(picked.parent)}
        assert len(keys) == 12  # no candidate twice
        for k, traj in zip(picked.parent, picked.traj):
            assert np.any(np.all(pool.traj[k] == traj, axis=(1, 2)) & pool.valid[k])
        subsets.append(frozenset(keys))
    assert len(set(subsets)) > 1  # the key changes the subset
    again = jax.tree_util.tree_map(np.asarray, select(jax.random.PRNGKey(0)))
    assert frozenset((int(k), again.traj[i].tobytes())
                     for i, k in enumerate(again.parent)) == subsets[0]


def test_gumbel_without_key_raises():
    cfg = dataclasses.replace(PlannerConfig(), child_selection="gumbel")
    pool = random_pool(np.random.default_rng(0))
    with pytest.raises(ValueError, match="needs a PRNG"):
        select_children(pool, cfg=cfg)


def test_force_keep_replaces_the_worst_slot_only_when_needed():
    scores = jnp.asarray([5.0, 4.0, 3.0, 2.0, 1.0, 0.0])
    nodes_valid = jnp.asarray([True, True, True, True, True, False])
    index, kept = masked_top_k(scores, nodes_valid, 3)
    fn = jax.jit(lambda node, on: force_keep(index, kept, node, on, nodes_valid))
    for node, on, expected in [(4, True, [0, 1, 4]), (4, False, [0, 1, 2]),
                               (1, True, [0, 1, 2]), (5, True, [0, 1, 2])]:  # 5 is invalid
        new_index, new_kept = fn(node, on)
        np.testing.assert_array_equal(np.asarray(new_index), expected)
        assert np.asarray(new_kept).all()
    # With fewer valid nodes than slots the forced node fills an empty slot.
    index, kept = masked_top_k(scores, jnp.asarray([True, False, False, True, False, False]), 3)
    new_index, new_kept = force_keep(index, kept, 2, True, jnp.ones(6, bool))
    assert int(new_index[2]) == 2 and np.asarray(new_kept).tolist() == [True, True, True]

"""Tree dynamic programming against brute-force enumeration."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtpp_jax.planner import NO_CHILD, tree_dp


def brute_force(first, first_valid, second, second_valid, parent):
    """Enumerate every (node, child) pair; fall back to the best lone node."""
    pairs = [(first[k] + second[m], k, m) for k in range(len(first)) if first_valid[k]
             for m in range(len(second)) if second_valid[m] and parent[m] == k]
    if pairs:
        value = max(v for v, _, _ in pairs)
        node = min(k for v, k, _ in pairs if v == value)
        child_value = max(second[m] for v, k, m in pairs if k == node)
        child = min(m for v, k, m in pairs if k == node and second[m] == child_value)
    else:
        candidates = [k for k in range(len(first)) if first_valid[k]]
        node = min(candidates, key=lambda k: (-first[k], k)) if candidates else 0
        child = NO_CHILD
    values = np.zeros(len(first), np.float32)
    has = np.zeros(len(first), bool)
    for v, k, _ in pairs:
        values[k] = v if not has[k] else max(values[k], v)
        has[k] = True
    return node, child, values, has


def random_trees(rng, batch, num_nodes, num_leaves):
    first = rng.normal(size=(batch, num_nodes)).astype(np.float32)
    second = rng.normal(size=(batch, num_leaves)).astype(np.float32)
    first_valid = rng.uniform(size=(batch, num_nodes)) < rng.uniform(0.2, 1.0, (batch, 1))
    second_valid = rng.uniform(size=(batch, num_leaves)) < rng.uniform(0.0, 1.0, (batch, 1))
    parent = rng.integers(0, num_nodes, (batch, num_leaves)).astype(np.int32)
    second_valid[:4] = False  # trees without any leaf -> fallback rule
    first_valid[4, 1:] = False  # one valid node
    return first, first_valid, second, second_valid, parent


@pytest.mark.parametrize("num_nodes,num_leaves", [(5, 30), (3, 4), (30, 30)])
def test_tree_dp_matches_brute_force(num_nodes, num_leaves):
    rng = np.random.default_rng(num_nodes * 100 + num_leaves)
    trees = random_trees(rng, 128, num_nodes, num_leaves)
    out = jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(tree_dp))(*trees))
    assert out.node_values.shape == (128, num_nodes) and out.best_node.dtype == np.int32
    fallbacks = 0
    for b in range(128):
        node, child, values, has = brute_force(*(x[b] for x in trees))
        assert out.best_node[b] == node and out.best_child[b] == child, b
        np.testing.assert_allclose(out.node_values[b], values, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(out.node_valid[b], has & trees[1][b])
        fallbacks += child == NO_CHILD
    assert 4 <= fallbacks < 128


def test_nodes_without_children_are_never_chosen_when_others_have_some():
    first = jnp.asarray([10.0, 0.0, -1.0])  # node 0 is best alone but has no child
    second = jnp.asarray([0.5, 2.0, 9.0])
    out = jax.jit(tree_dp)(first, jnp.asarray([True, True, True]), second,
                           jnp.asarray([True, True, False]), jnp.asarray([1, 2, 0]))
    assert int(out.best_node) == 2 and int(out.best_child) == 1  # -1 + 2 > 0 + 0.5
    np.testing.assert_array_equal(np.asarray(out.node_valid), [False, True, True])


def test_dp_gradients_are_finite_and_select_the_chosen_pair():
    rng = np.random.default_rng(3)
    first, first_valid, second, second_valid, parent = (x[8] for x in random_trees(rng, 16, 5,
                                                                                    30))

    def chosen_value(f, s):
        out = tree_dp(f, first_valid, s, second_valid, parent)
        return out.node_values[out.best_node], out

    grad_fn = jax.jit(jax.grad(chosen_value, argnums=(0, 1), has_aux=True))
    (g_first, g_second), out = grad_fn(jnp.asarray(first), jnp.asarray(second))
    assert int(out.best_child) != NO_CHILD
    np.testing.assert_array_equal(np.asarray(g_first), np.eye(5)[int(out.best_node)])
    np.testing.assert_array_equal(np.asarray(g_second), np.eye(30)[int(out.best_child)])
    # Sum of all node values: finite gradients even through masked (-inf) entries.
    g_all = jax.jit(jax.grad(lambda s: tree_dp(first, first_valid, s, second_valid,
                                               parent).node_values.sum()))(jnp.asarray(second))
    assert np.all(np.isfinite(np.asarray(g_all))) and np.all(np.asarray(g_all)[~second_valid] == 0)


def test_tree_dp_bad_shapes_raise():
    with pytest.raises(ValueError, match="tree_dp"):
        tree_dp(jnp.zeros(5), jnp.ones(4, bool), jnp.zeros(30), jnp.ones(30, bool),
                jnp.zeros(30, jnp.int32))

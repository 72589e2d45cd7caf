"""Model properties on the tiny config: masking invariance, branch permutation
equivariance, causality, per-branch attention vs a dense masked oracle, batch independence,
one compilation, dropout, cost weights and their gradients."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from model_helpers import random_scene, random_tree, randomise_masked

import configs
from dtpp_jax import config as config_lib
from dtpp_jax import model
from dtpp_jax.model.decoder import (branch_causal_probs, factorised_scene_attention,
                                    scene_attention_mix, scene_attention_probs)

BRANCHES = 6


def tiny(axis_attention=False, **overrides):
    return config_lib.replace(configs.load("tiny"), **{"model.axis_attention": axis_attention,
                                                      **overrides})


@pytest.fixture(scope="module")
def setups():
    """Per axis-attention setting (False, True; and (False, 'reference') for the reference
    kernel set, the others running the default): cfg, params, jitted full forward (compiled
    once each)."""
    out = {}
    for axis in (False, True, (False, "reference")):
        cfg = (tiny(axis[0], **{"model.kernels": axis[1]}) if isinstance(axis, tuple)
               else tiny(axis))
        params = model.init_params(jax.random.PRNGKey(1), cfg)

        def forward(p, scene, tree, valid, cfg=cfg):
            encoding = model.encode(p, scene, cfg=cfg)
            predictions = model.decode(p, encoding, scene, tree, valid, cfg=cfg)
            cost = model.branch_cost(p, encoding, scene, tree, predictions, valid, cfg=cfg)
            return encoding, predictions, cost

        out[axis] = (cfg, params, jax.jit(forward))
    return out


def inputs(seed, steps=30, invalid=(4,)):
    cfg = configs.load("tiny")
    rng = np.random.default_rng(seed)
    valid = np.ones(BRANCHES, bool)
    valid[list(invalid)] = False
    return random_scene(cfg, seed), random_tree(rng, BRANCHES, steps), valid


@pytest.mark.parametrize("axis", [False, True, (False, "reference")])
def test_masked_entries_do_not_change_valid_outputs(setups, axis):
    cfg, params, forward = setups[axis]
    scene, tree, valid = inputs(0)
    enc, pred, cost = forward(params, scene, tree, valid)
    noisy_tree = tree.copy()
    noisy_tree[~valid] = np.random.default_rng(5).normal(size=noisy_tree[~valid].shape) * 50
    enc2, pred2, cost2 = forward(params, randomise_masked(scene, 1), noisy_tree, valid)
    tok = np.asarray(enc.token_valid)
    assert tok.sum() < tok.size  # the scene really has padding
    np.testing.assert_allclose(enc2.tokens[tok], enc.tokens[tok], rtol=1e-5, atol=1e-5)
    agents = np.asarray(scene.agents_valid[:10])
    assert not agents.all()
    rows = pred[valid][:, agents]
    np.testing.assert_allclose(pred2[valid][:, agents], rows, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(cost2.scores[valid], cost.scores[valid], rtol=1e-5, atol=1e-5)
    assert np.all(np.isneginf(np.asarray(cost2.scores[~valid])))
    assert np.all(np.isfinite(np.asarray(cost2.cost)))
    # The check can fail: a change under a valid entry does change the outputs.
    changed = scene.replace(lanes=np.asarray(scene.lanes) + 0.5)
    assert not np.allclose(forward(params, changed, tree, valid)[1][valid], pred[valid], atol=1e-3)


@pytest.mark.parametrize("axis", [False, True, (False, "reference")])
def test_branch_permutation_equivariance(setups, axis):
    cfg, params, forward = setups[axis]
    scene, tree, valid = inputs(2, invalid=(1,))
    perm = np.random.default_rng(0).permutation(BRANCHES)
    _, pred, cost = forward(params, scene, tree, valid)
    _, pred_p, cost_p = forward(params, scene, tree[perm], valid[perm])
    np.testing.assert_allclose(pred_p[valid[perm]], pred[perm][valid[perm]], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(cost_p.scores, cost.scores[perm], rtol=1e-5, atol=1e-5)


def test_causality_over_time_tokens(setups):
    """Changing ego steps of time tokens > t (except the last step, which is the branch
    embedding for every token) leaves the predictions of tokens <= t unchanged. Run with
    axis attention on (its branch-axis mixing must stay per time token)."""
    cfg, params, forward = setups[True]
    scene, tree, valid = inputs(3, steps=80, invalid=())
    _, pred, _ = forward(params, scene, tree, valid)
    for token in (0, 3, 6):
        edited = tree.copy()
        edited[:, 10 * (token + 1):79] += 3.0
        _, pred_e, _ = forward(params, scene, edited, valid)
        cut = 10 * (token + 1)
        np.testing.assert_allclose(pred_e[:, :, :cut], pred[:, :, :cut], rtol=1e-5, atol=1e-5)
        assert not np.allclose(pred_e[:, :, cut:], pred[:, :, cut:], atol=1e-3)


def test_branch_attention_equals_dense_masked_oracle():
    """Per-branch n x n causal attention == one dense (M*n) x (M*n) block-causal masked
    attention (the oracle) on valid branches."""
    rng = np.random.default_rng(0)
    agents, branches, steps, heads, dim = 3, 5, 8, 2, 4
    f = lambda *s: jnp.asarray(rng.normal(size=s).astype(np.float32))  # noqa: E731
    q_agent, q_tree, keys, values = f(agents, heads, dim), f(branches, steps, heads, dim), \
        f(branches, steps, heads, dim), f(branches, steps, heads, dim)
    valid = np.array([True, False, True, True, False])
    per_branch = jax.jit(jax.vmap(lambda qt, k, ok: branch_causal_probs(q_agent, qt, k, ok,
                                                                        mask_value=-1e9)))
    ours = jnp.einsum("mathj,mjhd->amthd", per_branch(q_tree, keys, jnp.asarray(valid)), values)
    # Dense oracle: flatten branch x time, block-diagonal causal mask, masked queries.
    query = (q_agent[:, None, None] + q_tree[None]).reshape(agents, branches * steps, heads, dim)
    flat_k, flat_v = keys.reshape(-1, heads, dim), values.reshape(-1, heads, dim)
    branch, time = np.repeat(np.arange(branches), steps), np.tile(np.arange(steps), branches)
    mask = ((branch[:, None] == branch[None]) & (time[None] <= time[:, None])
            & np.repeat(valid, steps)[:, None])
    logits = jnp.einsum("aqhd,khd->ahqk", query, flat_k) + jnp.where(mask, 0.0, -1e9)[None, None]
    dense = jnp.einsum("ahqk,khd->aqhd", jax.nn.softmax(logits, -1), flat_v)
    dense = dense.reshape(agents, branches, steps, heads, dim)
    np.testing.assert_allclose(ours[:, valid], dense[:, valid], rtol=1e-5, atol=1e-5)
    assert not np.allclose(ours[:, ~valid], dense[:, ~valid])  # oracle differs where masked


def test_factorised_scene_attention_equals_softmax():
    rng = np.random.default_rng(1)
    f = lambda *s: jnp.asarray(rng.normal(size=s).astype(np.float32) * 2)  # noqa: E731
    q_agent, q_tree, keys, values = f(4, 2, 8), f(5, 3, 2, 8), f(17, 2, 8), f(17, 2, 8)
    scene_valid = jnp.asarray(rng.random(17) > 0.3).at[0].set(True)
    branch_valid = jnp.asarray([True, False, True, True, True])

    @jax.jit
    def both(q_agent, q_tree, keys, values):
        probs = scene_attention_probs(q_agent, q_tree, keys, scene_valid=scene_valid,
                                      branch_valid=branch_valid, mask_value=-1e9)
        return scene_attention_mix(probs, values), factorised_scene_attention(
            q_agent, q_tree, keys, values, scene_valid=scene_valid, branch_valid=branch_valid)

    dense, fact = both(q_agent, q_tree, keys, values)
    np.testing.assert_allclose(fact, dense, rtol=1e-5, atol=1e-5)
    # The invalid branch gets the plain mean of all values (the reference's uniform rows).
    np.testing.assert_allclose(fact[:, 1], jnp.broadcast_to(values.mean(0), fact[:, 1].shape),
                               rtol=1e-5, atol=1e-6)


def test_vmap_over_scenes_equals_each_alone(setups):
    cfg, params, forward = setups[False]
    (s0, t0, v0), (s1, t1, v1) = inputs(10), inputs(11, invalid=(0, 2))
    batch = jax.tree_util.tree_map(lambda a, b: np.stack([a, b]), (s0, t0, v0), (s1, t1, v1))
    _, pred_b, cost_b = jax.jit(jax.vmap(forward._fun, in_axes=(None, 0, 0, 0)))(params, *batch)
    for i, (s, t, v) in enumerate(((s0, t0, v0), (s1, t1, v1))):
        _, pred, cost = forward(params, s, t, v)
        np.testing.assert_allclose(pred_b[i], pred, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(np.isneginf(cost_b.scores[i]), np.isneginf(cost.scores))
        np.testing.assert_allclose(cost_b.cost[i], cost.cost, rtol=1e-5, atol=1e-5)


def test_jit_compiles_once_for_two_scenes():
    cfg = tiny()
    params = model.init_params(jax.random.PRNGKey(0), cfg)
    traces = []

    @jax.jit
    def step(p, scene, tree, valid):
        traces.append(1)  # Python side effect: runs once per trace
        enc = model.encode(p, scene, cfg=cfg)
        return model.decode(p, enc, scene, tree, valid, cfg=cfg)

    a, b = inputs(20), inputs(21, invalid=(1, 3))
    out_a, out_b = step(params, *a), step(params, *b)
    assert len(traces) == 1
    assert not np.allclose(out_a, out_b)


def test_dropout_only_with_a_key(setups):
    cfg, params, forward = setups[False]
    scene, tree, valid = inputs(30)
    cfg0 = config_lib.replace(cfg, **{"model.dropout": 0.0})

    def predict(key, cfg):
        enc = model.encode(params, scene, cfg=cfg, dropout_key=key)
        dk = None if key is None else jax.random.fold_in(key, 1)
        return model.decode(params, enc, scene, tree, valid, cfg=cfg, dropout_key=dk)

    drop_fn = jax.jit(lambda key: (predict(key, cfg), predict(key, cfg0)))
    eval_a = forward(params, scene, tree, valid)[1]
    np.testing.assert_array_equal(forward(params, scene, tree, valid)[1], eval_a)
    (drop_1, rate_0), (drop_2, _) = drop_fn(jax.random.PRNGKey(1)), drop_fn(jax.random.PRNGKey(2))
    assert not np.allclose(drop_1, eval_a, atol=1e-4)
    assert not np.allclose(drop_1, drop_2, atol=1e-4)
    np.testing.assert_array_equal(drop_1, drop_fn(jax.random.PRNGKey(1))[0])
    # With a key the dense (droppable) scene-attention path runs; at rate 0 it equals eval.
    np.testing.assert_allclose(rate_0, eval_a, rtol=1e-5, atol=1e-5)


def test_rate_zero_training_gradients_equal_eval_gradients(setups):
    """With a dropout key at rate 0 (or attention dropout off) the decoder trains through
    dropped_attention's reverse rule; its parameter gradients equal autodiff of the
    factorised scene attention that planning (no key) uses."""
    cfg, params, _ = setups[False]
    scene, tree, valid = inputs(31)
    key = jax.random.PRNGKey(3)

    def loss(trainable, cfg, dropout_key):
        p = {"params": trainable, "constants": params["constants"]}
        enc = model.encode(p, scene, cfg=cfg)
        pred = model.decode(p, enc, scene, tree, valid, cfg=cfg, dropout_key=dropout_key)
        return jnp.mean(jnp.tanh(pred[valid]))

    cfg0 = config_lib.replace(cfg, **{"model.dropout": 0.0})
    eval_grads = jax.jit(jax.grad(lambda t: loss(t, cfg0, None)))(params["params"])
    train_grads = jax.jit(jax.grad(lambda t: loss(t, cfg0, key)))(params["params"])
    flat_eval = jax.tree_util.tree_leaves_with_path(eval_grads)
    flat_train = jax.tree_util.tree_leaves(train_grads)
    overall = max(float(jnp.max(jnp.abs(e))) for _, e in flat_eval)
    scene_query = 0
    for (path, e), g in zip(flat_eval, flat_train):
        name = jax.tree_util.keystr(path)
        scene_query += "scene_block" in name and "query" in name
        # Leaves whose exact gradient is 0 (e.g. a key bias under softmax) hold rounding
        # noise: compare those against the overall scale.
        scale = max(float(jnp.max(jnp.abs(e))), 1e-3 * overall)
        np.testing.assert_allclose(np.asarray(g) / scale, np.asarray(e) / scale, atol=2e-5,
                                   err_msg=name)
    assert scene_query > 0  # the scene attention's own parameters were compared
    # Attention-weight dropout off, block dropout on: the scene attention is still the kernel
    # (at rate 0), so only the block dropout moves the output away from eval.
    no_weights = config_lib.replace(cfg, **{"model.attention_dropout": False})
    grads = jax.jit(jax.grad(lambda t: loss(t, no_weights, key)))(params["params"])
    assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree_util.tree_leaves(grads))


def test_cost_weight_gradients_finite_and_exact(setups):
    cfg, params, forward = setups[False]
    scene, tree, valid = inputs(40)
    enc, pred, cost = forward(params, scene, tree, valid)
    assert cost.weights.shape == (model.num_cost_weights(cfg=cfg.model),) == (10,)
    assert float(cost.collision_weight) == float(cost.weights[-1])  # learned: last entry

    def total_score(weights):
        out = model.branch_cost(params, enc, scene, tree, pred, valid, cfg=cfg,
                                weights_override=weights)
        return jnp.sum(jnp.where(valid, out.scores, 0.0))

    grad = jax.jit(jax.grad(total_score))(cost.weights)
    total_score = jax.jit(total_score)
    assert np.all(np.isfinite(np.asarray(grad))) and np.any(np.asarray(grad) != 0)
    # score = -(features . w + w_col * collision): the gradient is minus the summed features.
    features = jnp.concatenate([cost.ego_features, cost.latent_features,
                                cost.collision_feature[:, None]], axis=-1)
    np.testing.assert_allclose(grad, -jnp.sum(features[valid], 0), rtol=1e-5, atol=1e-5)
    step = np.zeros(10, np.float32)
    step[2] = 1e-2
    fd = (total_score(cost.weights + step) - total_score(cost.weights - step)) / 2e-2
    np.testing.assert_allclose(fd, grad[2], rtol=1e-3, atol=1e-3)


@pytest.mark.slow
def test_model_gradients_finite(setups):
    cfg, params, forward = setups[True]
    scene, tree, valid = inputs(41)

    def loss(trainable):
        p = {"params": trainable, "constants": params["constants"]}
        _, pred, cost = forward._fun(p, scene, tree, valid)
        return jnp.mean(pred[valid] ** 2) + jnp.sum(jnp.where(valid, cost.cost, 0.0))

    grads = jax.jit(jax.grad(loss))(params["params"])
    leaves = jax.tree_util.tree_leaves(grads)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in leaves)
    assert sum(float(jnp.sum(jnp.abs(g))) > 0 for g in leaves) > 0.9 * len(leaves)


def test_cost_weight_modes():
    scene_a, tree, valid = inputs(50)
    scene_b = inputs(51)[0]
    for mode, should_differ in (("constant", False), ("context", True)):
        cfg = tiny(**{"model.cost_weights": mode, "model.learned_collision_weight": False})
        params = model.init_params(jax.random.PRNGKey(2), cfg)

        def weights(scene):
            enc = model.encode(params, scene, cfg=cfg)
            pred = jnp.zeros((BRANCHES, 10, 30, 3))  # the weights do not depend on it
            return model.branch_cost(params, enc, scene, tree, pred, valid, cfg=cfg)

        fn = jax.jit(weights)
        out_a, out_b = fn(scene_a), fn(scene_b)
        assert out_a.weights.shape == (9,)  # 4 ego + 5 latent, collision fixed
        assert float(out_a.collision_weight) == cfg.model.collision_weight
        assert np.allclose(out_a.weights, out_b.weights) != should_differ
        expected = model.cost_from_features(out_a.ego_features, out_a.latent_features,
                                            out_a.collision_feature, out_a.weights,
                                            out_a.collision_weight)
        np.testing.assert_allclose(out_a.cost, expected, rtol=1e-6, atol=1e-6)


def test_init_follows_pytorch_default_rules():
    cfg = tiny()
    params = model.init_params(jax.random.PRNGKey(0), cfg)["params"]
    kernel = params["decoder"]["trajectory_head"]["layer_0"]["kernel"]
    bound = 1 / np.sqrt(kernel.shape[0])
    assert float(jnp.max(jnp.abs(kernel))) <= bound and float(jnp.std(kernel)) > 0.4 * bound
    norm = params["decoder"]["scene_block"]["norm_1"]
    np.testing.assert_array_equal(norm["scale"], 1.0)
    np.testing.assert_array_equal(norm["bias"], 0.0)
    again = model.init_params(jax.random.PRNGKey(0), cfg)["params"]
    other = model.init_params(jax.random.PRNGKey(1), cfg)["params"]
    np.testing.assert_array_equal(again["encoder"]["ego_lstm"]["w_hh_l1"],
                                  params["encoder"]["ego_lstm"]["w_hh_l1"])
    assert not np.allclose(other["encoder"]["ego_lstm"]["w_hh_l1"],
                           params["encoder"]["ego_lstm"]["w_hh_l1"])


def test_bad_tree_length_is_rejected(setups):
    cfg, params, _ = setups[False]
    scene, tree, valid = inputs(60, steps=30)
    enc = model.encode(params, scene, cfg=cfg)
    with pytest.raises(ValueError, match="35 steps; expected a multiple of 10"):
        model.decode(params, enc, scene, np.zeros((BRANCHES, 35, 6), np.float32), valid, cfg=cfg)


@pytest.mark.parametrize("steps", [30, 80])
def test_shared_first_ego_token_equals_per_agent_computation(steps):
    """Eval mode computes the ego block's token 0 once per branch; with dropout rate 0 the
    training path computes it for every agent: the predictions agree, invalid branch included."""
    cfg = tiny(False, **{"model.dropout": 0.0})
    params = model.init_params(jax.random.PRNGKey(4), cfg)
    scene, tree, valid = inputs(6, steps=steps, invalid=(2,))
    encoding = model.encode(params, scene, cfg=cfg)
    shared = model.decode(params, encoding, scene, tree, valid, cfg=cfg)
    per_agent = model.decode(params, encoding, scene, tree, valid, cfg=cfg,
                             dropout_key=jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(shared), np.asarray(per_agent), rtol=1e-5, atol=1e-5)
    # The check can fail: token 0's predictions do depend on the branch.
    assert not np.allclose(shared[0, :, :10], shared[1, :, :10], atol=1e-4)

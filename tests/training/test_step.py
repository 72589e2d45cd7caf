"""The one jitted training step: learning, determinism, compile-once, masking, gradients."""
import jax
import jax.numpy as jnp
import numpy as np

from dtpp_jax.planner.branches import first_stage_branches
from dtpp_jax.planner.plan import initial_state, run_tree
from dtpp_jax import model
from dtpp_jax.training.step import sample_losses
from dtpp_jax.scene import index


def test_step_learns_compiles_once_and_is_deterministic(tiny_train, tiny_batches):
    params, _, opt_state, step = tiny_train
    key = jax.random.PRNGKey(3)
    # Determinism: the same inputs give bitwise the same update.
    p1, _, m1 = step(params, opt_state, tiny_batches[0], key)
    p2, _, m2 = step(params, opt_state, tiny_batches[0], key)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(p1),
                                                     jax.tree_util.tree_leaves(p2)))
    assert float(m1["loss"]) == float(m2["loss"])
    # One update reaches every part of the model (encoder, decoder, ego head, cost).
    for name, before in params["params"].items():
        moved = max(float(jnp.max(jnp.abs(a - b))) for a, b in
                    zip(jax.tree_util.tree_leaves(before),
                        jax.tree_util.tree_leaves(p1["params"][name])))
        assert moved > 0.0, f"no update reaches {name}"
    for a, b in zip(jax.tree_util.tree_leaves(params["constants"]),
                    jax.tree_util.tree_leaves(p1["constants"])):
        np.testing.assert_array_equal(a, b)  # constants (positional encodings) never move
    # Smoke learning: 40 steps alternating two batches; the loss must fall by 1.5x
    # (measured 1.70-1.73x over two keys; 1.48-1.50x after 30 steps).
    first = float(m1["loss"])
    losses_seen = []
    p, s = params, opt_state
    for i in range(40):
        p, s, m = step(p, s, tiny_batches[i % 2], jax.random.fold_in(key, i))
        losses_seen.append(float(m["loss"]))
        assert np.isfinite(losses_seen[-1])
    late = float(np.mean(losses_seen[-6:]))
    assert late < first / 1.5, f"loss {first:.3f} -> {late:.3f}: did not fall by 1.5x"
    # Compile once: two different batches of the same shape, many calls, one trace.
    assert step.traces == 1


def test_sample_without_label_is_masked_not_dropped(tiny_cfg, tiny_batches):
    params = model.init_params(jax.random.PRNGKey(1), tiny_cfg)
    sample = index(tiny_batches[0], 0)
    far = sample.replace(truth=sample.truth.replace(
        ego_future=sample.truth.ego_future + np.asarray([0.0, 30.0, 0.0], np.float32)))
    terms, _ = jax.jit(lambda p, s: sample_losses(p, s, cfg=tiny_cfg))(params, far)
    assert not bool(terms.stage1_label_valid) and not bool(terms.stage2_label_valid)
    assert np.isfinite(float(terms.total)) and float(terms.aux) > 0.0
    # Its total is only the auxiliary terms: the label-dependent ones are masked out.
    lc = tiny_cfg.loss
    penalty = lc.cost_weight_reg * terms.weight_penalty
    expected = (lc.aux_weight * terms.aux_3s + penalty
                + lc.stage2_weight * (lc.aux_weight * terms.aux + penalty))
    np.testing.assert_allclose(float(terms.total), float(expected), rtol=1e-5)


def test_teacher_forcing_keeps_the_label_node(tiny_cfg, tiny_batches):
    params = model.init_params(jax.random.PRNGKey(2), tiny_cfg)
    sample = index(tiny_batches[1], 2)
    scene = sample.scene

    def kept_with(force):
        enc = model.encode(params, scene, cfg=tiny_cfg)
        v0, a0 = initial_state(scene)
        first = first_stage_branches(scene.paths, scene.paths_valid, v0, a0, scene.speed_limit,
                                     cfg=tiny_cfg.planner)
        # Force the WORST valid node so that top-k alone would never keep it.
        out = run_tree(params, scene, enc, cfg=tiny_cfg, first=first)
        worst = jnp.argmin(jnp.where(first.valid, out.tree.first_scores, jnp.inf))
        forced = run_tree(params, scene, enc, cfg=tiny_cfg, first=first,
                          force_keep=(worst.astype(jnp.int32), jnp.asarray(force)))
        return worst, out.tree.kept_index, forced.tree.kept_index, forced.tree.kept_valid

    worst, plain, forced, forced_valid = jax.jit(kept_with, static_argnums=0)(True)
    assert int(worst) not in np.asarray(plain).tolist()
    assert int(worst) in np.asarray(forced)[np.asarray(forced_valid)].tolist()

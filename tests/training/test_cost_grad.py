"""Cost-weight gradients: jax.grad against central finite differences; weight fitting."""
import functools

import jax
import jax.numpy as jnp
import numpy as np

from dtpp_jax import model
from dtpp_jax.scene import index
from dtpp_jax.training.cost_grad import (decoded_weights, fit_cost_weights, irl_loss,
                                         selected_branch_probability)


def test_irl_loss_gradient_matches_central_differences(tiny_cfg, tiny_batches):
    params = model.init_params(jax.random.PRNGKey(4), tiny_cfg)
    batch = tiny_batches[0]
    weights = jax.jit(functools.partial(decoded_weights, cfg=tiny_cfg))(params, index(batch, 0).scene)
    loss = jax.jit(functools.partial(irl_loss, cfg=tiny_cfg))
    grad = jax.jit(jax.grad(functools.partial(irl_loss, cfg=tiny_cfg)))(weights, params, batch)
    assert np.all(np.isfinite(grad)) and float(jnp.abs(grad).max()) > 0
    eps = 1e-2
    for j in range(weights.shape[0]):
        e = jnp.zeros_like(weights).at[j].set(eps)
        fd = (float(loss(weights + e, params, batch)) - float(loss(weights - e, params, batch))) / (2 * eps)
        assert abs(fd - float(grad[j])) <= 2e-3 + 0.05 * abs(fd), (j, fd, float(grad[j]))


def test_selected_branch_probability_has_a_gradient(tiny_cfg, tiny_batches):
    params = model.init_params(jax.random.PRNGKey(5), tiny_cfg)
    scene = index(tiny_batches[1], 0).scene
    weights = jax.jit(functools.partial(decoded_weights, cfg=tiny_cfg))(params, scene)
    # The weights decoded without a tree are the ones the planner's cost uses.
    from dtpp_jax.planner.plan import plan

    in_tree = jax.jit(functools.partial(plan, cfg=tiny_cfg))(params, scene).tree.first_aux.cost.weights
    np.testing.assert_allclose(np.asarray(weights), np.asarray(in_tree), rtol=1e-6)
    value, grad = jax.jit(jax.value_and_grad(
        functools.partial(selected_branch_probability, cfg=tiny_cfg)))(weights, params, scene)
    assert 0.0 < float(value) <= 1.0
    assert np.all(np.isfinite(grad)) and float(jnp.abs(grad).max()) > 0


def test_fitting_weights_with_frozen_predictor_lowers_the_irl_loss(tiny_cfg, tiny_batches):
    params = model.init_params(jax.random.PRNGKey(6), tiny_cfg)
    batch = tiny_batches[0]
    weights = jax.jit(functools.partial(decoded_weights, cfg=tiny_cfg))(params, index(batch, 0).scene)
    fit = jax.jit(functools.partial(fit_cost_weights, cfg=tiny_cfg, steps=25, learning_rate=0.1))
    fitted, history = fit(params, batch, weights)
    assert np.all(np.asarray(fitted) > 0)
    assert float(history[-1]) < float(history[0]), np.asarray(history)

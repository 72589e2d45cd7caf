"""Cost-weight experiments: gradients of planning outcomes with respect to the cost weights,
and fitting the weights alone by gradient with the predictor frozen.

The weights enter the planner through `weights_override` (the layout of
model.CostOutput.weights: 4 ego-feature weights, the latent-feature weights, and the
collision weight last when it is learned). Top-k pruning and the DP choice are piecewise
constant in the weights, so gradients are those of the scores with the tree held fixed;
they match finite differences wherever a small change does not flip a pruning decision.

    weights = decoded_weights(params, scene, cfg=cfg)
    g = jax.grad(irl_loss)(weights, params, batch, cfg=cfg)
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax

from dtpp_jax import model
from dtpp_jax.config import Config
from dtpp_jax.masked import masked_mean
from dtpp_jax.planner.plan import plan
from dtpp_jax.scene import Sample, Scene
from dtpp_jax.training.step import sample_losses


def decoded_weights(params, scene: Scene, *, cfg: Config) -> jax.Array:
    """The cost weights (W,) the model decodes for one scene (constant-weight models: the
    same for every scene). They depend on the encoding only, so one placeholder branch
    stands in for the tree."""
    encoding = model.encode(params, scene, cfg=cfg)
    steps = cfg.model.steps_per_token
    tree = jnp.zeros((1, steps, 6), jnp.float32)
    predictions = jnp.zeros((1, cfg.model.num_predicted_agents, steps, 3), jnp.float32)
    cost = model.branch_cost(params, encoding, scene, tree, predictions, jnp.ones((1,), bool),
                             cfg=cfg)
    return cost.weights


def irl_loss(weights: jax.Array, params, batch: Sample, *, cfg: Config) -> jax.Array:
    """Mean IRL cross-entropy (stage 1 + stage2_weight * stage 2) over a batch, as a
    function of the cost weights (W,); samples without a label are masked out."""

    def one(sample):
        terms, _ = sample_losses(params, sample, cfg=cfg, weights_override=weights)
        s1 = jnp.where(terms.stage1_label_valid, terms.stage1_irl, 0.0)
        s2 = jnp.where(terms.stage2_label_valid, terms.stage2_irl, 0.0)
        return s1 + cfg.loss.stage2_weight * s2, terms.stage1_label_valid

    values, valid = jax.vmap(one)(batch)
    return masked_mean(values, valid)


def selected_branch_probability(weights: jax.Array, params, scene: Scene, *, cfg: Config,
                                temperature: float = 1.0) -> jax.Array:
    """Softmax probability () of the chosen stage-2 branch among the valid ones, as a
    function of the cost weights (W,); its gradient says how a weight change moves the
    planner's confidence in its plan."""
    out = plan(params, scene, cfg=cfg, weights_override=weights)
    tree = out.tree
    logits = jnp.where(tree.second_stage.valid, tree.second_scores / temperature,
                       cfg.loss.masked_logit)
    return jax.nn.softmax(logits)[jnp.maximum(tree.best_child, 0)]


def fit_cost_weights(params, batch: Sample, initial_weights: jax.Array, *, cfg: Config,
                     steps: int = 100, learning_rate: float = 0.05) -> tuple[jax.Array, jax.Array]:
    """Fit the cost weights (W,) by Adam on the IRL loss with the predictor frozen.

    Weights stay positive through a softplus parametrisation. Returns the fitted weights
    (W,) and the loss history (steps,). Wrap in jax.jit(..., static_argnames=('cfg', 'steps')).
    """
    raw = _inverse_softplus(jnp.asarray(initial_weights, jnp.float32))
    optimizer = optax.adam(learning_rate)

    def loss_of(raw_weights):
        return irl_loss(jax.nn.softplus(raw_weights), params, batch, cfg=cfg)

    def update(carry, _):
        raw_weights, state = carry
        value, grad = jax.value_and_grad(loss_of)(raw_weights)
        updates, state = optimizer.update(grad, state, raw_weights)
        return (optax.apply_updates(raw_weights, updates), state), value

    (raw, _), history = jax.lax.scan(update, (raw, optimizer.init(raw)), None, length=steps)
    return jax.nn.softplus(raw), history


def _inverse_softplus(x: jax.Array) -> jax.Array:
    return x + jnp.log(-jnp.expm1(-x))


def cost_weight_sensitivity(weights: jax.Array, params, scene: Scene, *, cfg: Config) -> Any:
    """Jacobian (M2, W) of the stage-2 branch scores with respect to the cost weights."""

    def scores(w):
        return plan(params, scene, cfg=cfg, weights_override=w).tree.second_scores

    return jax.jacobian(scores)(weights)

"""The optimizer: gradient-norm clipping + AdamW with a step-halving schedule."""
from __future__ import annotations

import jax
import optax

from dtpp_jax.config import OptimConfig


def learning_rate_schedule(cfg: OptimConfig, steps_per_epoch: int) -> optax.Schedule:
    """lr(step) = base * factor ** n, n = number of `decay_every_epochs` boundaries passed
    after `decay_start_epochs` (reference: halve every 5 epochs; paper: every 2 after 10)."""
    if cfg.decay_every_epochs <= 0:
        return optax.constant_schedule(cfg.learning_rate)
    steps_per_epoch = max(int(steps_per_epoch), 1)
    first = cfg.decay_start_epochs + cfg.decay_every_epochs
    boundaries = {(first + k * cfg.decay_every_epochs) * steps_per_epoch: cfg.decay_factor
                  for k in range(64)}
    return optax.piecewise_constant_schedule(cfg.learning_rate, boundaries)


def trainable_mask(params):
    """True for the trainable collection params["params"], False for constants (the
    positional encodings under params["constants"] must never be decayed or updated)."""
    return {name: jax.tree_util.tree_map(lambda _: name == "params", tree)
            for name, tree in params.items()}


def make_optimizer(cfg: OptimConfig, steps_per_epoch: int,
                   mask=trainable_mask) -> optax.GradientTransformation:
    """clip_by_global_norm(grad_clip_norm) then AdamW(schedule, weight_decay), applied to the
    leaves `mask` marks True; every other leaf gets a zero update.

    mask: a pytree of bools or a function params -> pytree of bools; the default trains
    params["params"]. Pass a narrower mask to fit a part alone (e.g. the cost weights with
    the predictor frozen).
    """
    tx = optax.chain(
        optax.clip_by_global_norm(cfg.grad_clip_norm),
        optax.adamw(learning_rate_schedule(cfg, steps_per_epoch), weight_decay=cfg.weight_decay),
    )
    return optax.chain(optax.masked(tx, mask), optax.masked(optax.set_to_zero(), _invert(mask)))


def _invert(mask):
    if callable(mask):
        return lambda params: jax.tree_util.tree_map(lambda m: not m, mask(params))
    return jax.tree_util.tree_map(lambda m: not m, mask)

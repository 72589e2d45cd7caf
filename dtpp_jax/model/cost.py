"""Learned branch cost: hand-made ego features, latent interaction features, collision
feature, softplus cost weights. cost = sum_j w_j f_j + w_col * collision; score = -cost.

Features over the stage horizon T (the tree's first T steps, dt = 0.1 s):
  ego (4): -clip(mean v, 0, 15)/15, clip(mean|a|, 0, 4)/4, clip(mean|jerk|, 0, 6)/6,
           clip(mean|v^2 kappa|, 0, 5)/5 (the clip applies to the mean);
  latent (L): per agent and step 10 relative values -> MLP -> max over agents -> mean over
           time -> MLP -> sigmoid (the reference's non-rotational "relative" values);
  collision: sum over valid agents and steps of exp(-scale * |ego_xy - agent_xy|^2).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import linen as nn

from dtpp_jax.config import ModelConfig
from dtpp_jax.model.layers import MLP

EGO_FEATURE_NAMES = ("speed", "acceleration", "jerk", "lateral_acceleration")


def _first_repeated_diff(x, dt: float):
    """Finite difference along axis -1 divided by dt, the first value repeated: (..., T)."""
    d = (x[..., 1:] - x[..., :-1]) / dt
    return jnp.concatenate([d[..., :1], d], axis=-1)


def ego_features(ego_tree, *, dt: float = 0.1):
    """Hand-made comfort/progress features of each branch.

    ego_tree: (M, T, 6) [x, y, yaw, v, a, curvature]. Returns (M, 4) f32 (EGO_FEATURE_NAMES).
    """
    speed, accel, curvature = ego_tree[..., 3], ego_tree[..., 4], ego_tree[..., 5]
    jerk = _first_repeated_diff(accel, dt)
    return jnp.stack([
        -jnp.clip(jnp.mean(speed, -1), 0.0, 15.0) / 15.0,
        jnp.clip(jnp.mean(jnp.abs(accel), -1), 0.0, 4.0) / 4.0,
        jnp.clip(jnp.mean(jnp.abs(jerk), -1), 0.0, 6.0) / 6.0,
        jnp.clip(jnp.mean(jnp.abs(speed * speed * curvature), -1), 0.0, 5.0) / 5.0,
    ], axis=-1)


def interaction_inputs(ego_tree, predictions, agent_attributes, agent_valid, *, dt: float = 0.1):
    """Per branch, agent and step the 10 interaction values the latent MLP reads.

    ego_tree (M, T, 6); predictions (M, A, T, 3) agent (x, y, heading); agent_attributes
    (A, 5) present length, width, is_vehicle, is_pedestrian, is_bicycle; agent_valid (A,).
    Returns (M, A, T, 10): [dx cos r, dy sin r, r, (vx_a - v cos yaw) cos r,
    (vy_a - v sin yaw) sin r, attributes], r = wrap(heading_a - yaw), zero for invalid agents.
    """
    ego = ego_tree[:, None]  # (M, 1, T, 6)
    relative_yaw = predictions[..., 2] - ego[..., 2]
    relative_yaw = jnp.arctan2(jnp.sin(relative_yaw), jnp.cos(relative_yaw))
    cos_r, sin_r = jnp.cos(relative_yaw), jnp.sin(relative_yaw)
    dx, dy = predictions[..., 0] - ego[..., 0], predictions[..., 1] - ego[..., 1]
    agent_vx = _first_repeated_diff(predictions[..., 0], dt)
    agent_vy = _first_repeated_diff(predictions[..., 1], dt)
    ego_vx, ego_vy = ego[..., 3] * jnp.cos(ego[..., 2]), ego[..., 3] * jnp.sin(ego[..., 2])
    motion = jnp.stack([dx * cos_r, dy * sin_r, relative_yaw, (agent_vx - ego_vx) * cos_r,
                        (agent_vy - ego_vy) * sin_r], axis=-1)  # (M, A, T, 5)
    attributes = jnp.broadcast_to(agent_attributes[None, :, None, :],
                                  motion.shape[:3] + agent_attributes.shape[-1:])
    values = jnp.concatenate([motion, attributes], axis=-1)
    return values * agent_valid[None, :, None, None].astype(values.dtype)


def collision_feature(ego_tree, predictions, agent_valid, *, scale: float):
    """(M,) sum over valid agents and steps of exp(-scale * squared ego-agent distance).

    ego_tree (M, T, 6), predictions (M, A, T, 3), agent_valid (A,).
    """
    d2 = jnp.sum(jnp.square(ego_tree[:, None, :, :2] - predictions[..., :2]), axis=-1)
    closeness = jnp.exp(-scale * d2) * agent_valid[None, :, None].astype(d2.dtype)
    return jnp.sum(closeness, axis=(1, 2))


def cost_from_features(ego_feats, latent_feats, collision, weights, collision_weight):
    """Branch cost (M,) = [ego (M, 4), latent (M, L)] @ weights[:4 + L] + collision_weight * collision.

    weights: (>= 4 + L,) non-negative cost weights (extra trailing entries are ignored);
    collision_weight: (). Pure and differentiable in every argument (jax.grad-friendly).
    """
    features = jnp.concatenate([ego_feats, latent_feats], axis=-1)
    linear = features @ weights[: features.shape[-1]]
    return linear + collision_weight * collision


class CostNet(nn.Module):
    """Learned parts of the cost.

    __call__(interaction (M, A, T, 10), weight_input (D,)) ->
      (latent (M, L) in (0, 1), weights (W,) softplus), W = 4 + L (+ 1 if the collision
      weight is learned: then it is the last entry).
    """

    cfg: ModelConfig

    @nn.compact
    def __call__(self, interaction, weight_input):
        c = self.cfg
        per_step = MLP((c.cost_hidden, c.interaction_dim), "relu", c.compute_dtype,
                       name="interaction_encoder")(interaction)  # (M, A, T, I)
        pooled = jnp.mean(jnp.max(per_step, axis=1), axis=1)  # max over agents, mean over time
        latent = jax.nn.sigmoid(MLP((c.cost_hidden, c.num_latent_features), "elu",
                                    c.compute_dtype, name="interaction_decoder")(pooled))
        raw = MLP((c.cost_hidden, num_cost_weights(cfg=c)), "elu", c.compute_dtype,
                  name="weights_mlp")(weight_input)
        return latent, softplus(raw)


def softplus(x):
    """PyTorch's Softplus(beta=1, threshold=20): x where x > 20, else log1p(exp(x))."""
    return jnp.where(x > 20.0, x, jnp.log1p(jnp.exp(jnp.minimum(x, 20.0))))


def num_cost_weights(*, cfg: ModelConfig) -> int:
    """4 ego + L latent weights, plus the collision weight when it is learned."""
    return 4 + cfg.num_latent_features + int(cfg.learned_collision_weight)

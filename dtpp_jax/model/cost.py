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
from dtpp_jax.geometry import wrap_angle_atan2
from dtpp_jax.model.kernels import Numerics, numerics_for
from dtpp_jax.model.initialization import torch_uniform
from dtpp_jax.model.layers import MLP, PartsLinear, add_last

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


def interaction_motion(ego_tree, predictions, *, dt: float = 0.1):
    """Per branch, agent and step the 5 motion values the latent MLP reads.

    ego_tree (M, T, 6) [x, y, yaw, v, a, kappa]; predictions (M, A, T, 3) agent
    (x, y, heading). Returns (M, A, T, 5): [dx cos r, dy sin r, r, (vx_a - v cos yaw) cos r,
    (vy_a - v sin yaw) sin r], r = wrap(heading_a - yaw), d = agent - ego, agent velocity =
    diff(xy) / dt with the first value repeated (the reference's non-rotational values).
    """
    ego = ego_tree[:, None]  # (M, 1, T, 6)
    relative_yaw = predictions[..., 2] - ego[..., 2]
    relative_yaw = wrap_angle_atan2(relative_yaw)
    cos_r, sin_r = jnp.cos(relative_yaw), jnp.sin(relative_yaw)
    dx, dy = predictions[..., 0] - ego[..., 0], predictions[..., 1] - ego[..., 1]
    agent_vx = _first_repeated_diff(predictions[..., 0], dt)
    agent_vy = _first_repeated_diff(predictions[..., 1], dt)
    ego_vx, ego_vy = ego[..., 3] * jnp.cos(ego[..., 2]), ego[..., 3] * jnp.sin(ego[..., 2])
    return jnp.stack([dx * cos_r, dy * sin_r, relative_yaw, (agent_vx - ego_vx) * cos_r,
                      (agent_vy - ego_vy) * sin_r], axis=-1)


def interaction_inputs(ego_tree, predictions, agent_attributes, agent_valid, *, dt: float = 0.1):
    """The full 10 interaction values per branch, agent and step (M, A, T, 10):
    interaction_motion (5) then agent_attributes (A, 5) (length, width, is_vehicle,
    is_pedestrian, is_bicycle), all zero for invalid agents (agent_valid (A,) bool).
    """
    motion = interaction_motion(ego_tree, predictions, dt=dt)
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


class MaxPooledLinear(nn.Module):
    """max over axis 1 of (x @ W + b), computed as max(x @ W) + b (exact: adding a constant
    is monotone) by the kernel set's max_pooled_matmul. __call__(x (M, A, T, F)) ->
    (M, T, features). Params as Linear.
    """

    features: int
    numerics: Numerics = Numerics()

    @nn.compact
    def __call__(self, x):
        fan_in = x.shape[-1]
        kernel = self.param("kernel", torch_uniform(fan_in), (fan_in, self.features))
        bias = self.param("bias", torch_uniform(fan_in), (self.features,))
        pooled = self.numerics.ops.max_pooled_matmul(x, kernel, self.numerics.dtype)
        return add_last(pooled, bias)


class CostNet(nn.Module):
    """Learned parts of the cost.

    __call__(motion (M, A, T, 5), attributes (A, 5), agent_valid (A,), weight_input (D,)) ->
      (latent (M, L) in (0, 1), weights (W,) softplus), W = 4 + L (+ 1 if the collision
      weight is learned: then it is the last entry). The interaction MLP reads
      [motion, attributes] * agent_valid (see interaction_inputs); invalid agents still
      take part in the max over agents with the MLP of a zero vector, as in the reference.
    """

    cfg: ModelConfig

    @nn.compact
    def __call__(self, motion, attributes, agent_valid, weight_input):
        c, n = self.cfg, numerics_for(self.cfg)
        keep = agent_valid.astype(motion.dtype)
        hidden = PartsLinear(c.cost_hidden, n, name="interaction_encoder_0")(
            [motion * keep[None, :, None, None], (attributes * keep[:, None])[None, :, None, :]])
        per_step = MaxPooledLinear(c.interaction_dim, n,
                                   name="interaction_encoder_1")(jax.nn.relu(hidden))  # (M, T, I)
        pooled = n.ops.mean_over_steps(per_step)  # (after the max over agents) mean over time
        latent = jax.nn.sigmoid(MLP((c.cost_hidden, c.num_latent_features), "elu", n,
                                    name="interaction_decoder")(pooled))
        raw = MLP((c.cost_hidden, num_cost_weights(cfg=c)), "elu", n,
                  name="weights_mlp")(weight_input)
        return latent, softplus(raw)


def softplus(x):
    """PyTorch's Softplus(beta=1, threshold=20): x where x > 20, else log1p(exp(x))."""
    return jnp.where(x > 20.0, x, jnp.log1p(jnp.exp(jnp.minimum(x, 20.0))))


def num_cost_weights(*, cfg: ModelConfig) -> int:
    """4 ego + L latent weights, plus the collision weight when it is learned."""
    return 4 + cfg.num_latent_features + int(cfg.learned_collision_weight)

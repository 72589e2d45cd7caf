"""Ego-conditioned, query-centric decoder: one call predicts every agent's future under
every branch of the ego tree.

For each predicted agent (shared weights) and each branch m, time token t:
  query = agent token + time_embedding[t] + branch embedding (ego step MLP at step T-1);
  block 1 attends to the scene tokens, block 2 to the branch's own ego time tokens <= t
  (an n x n causal problem vmapped over branches; no (M*n) x (M*n) mask is ever built);
  [block 1, block 2] -> MLP -> 10 steps x (x, y, heading) offsets + the agent's present pose.
Only T / 10 time tokens exist (stage 1 computes 3, not 8); block 2's output at token 0 is
agent-independent without dropout and is then computed once per branch. Optional multi-axis
self-attention (paper) mixes block 2's output over agents and then over branches.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import linen as nn

from dtpp_jax.config import ModelConfig
from dtpp_jax.model.attention import CrossAttentionBlock, SelfAttentionLayer, masked_softmax
from dtpp_jax.model.kernels import numerics_for
from dtpp_jax.model.kernels.common import cast_einsum as einsum
from dtpp_jax.model.kernels.reference import scene_attention_mix, scene_attention_weights
from dtpp_jax.model.initialization import normal_init
from dtpp_jax.model.layers import MLP, Linear, PartsLinear


def time_token_count(steps: int, *, cfg: ModelConfig) -> int:
    """Number of time tokens for a tree of `steps` steps; raises ValueError if not whole."""
    if steps % cfg.steps_per_token or not 0 < steps // cfg.steps_per_token <= cfg.max_time_tokens:
        raise ValueError(f"ego_tree has {steps} steps; expected a multiple of "
                         f"{cfg.steps_per_token} up to {cfg.steps_per_token * cfg.max_time_tokens}")
    return steps // cfg.steps_per_token


def scene_attention_logits(q_agent, q_tree, keys, compute_dtype=jnp.float32):
    """The two parts of the scene attention's logits: q_agent (A, H, dh), q_tree (M, n, H, dh),
    keys (N, H, dh) -> agent part (H, A, N), tree part (H, M, n, N) float32; the logits of
    query (a, m, t) are their sum."""
    return (einsum("ahd,khd->hak", q_agent, keys, compute_dtype),
            einsum("mnhd,khd->hmnk", q_tree, keys, compute_dtype))


def scene_attention_probs(q_agent, q_tree, keys, *, scene_valid, branch_valid, mask_value,
                          compute_dtype=jnp.float32):
    """Weights of every (agent, branch, time) query over the scene tokens, heads first.

    q_agent (A, H, dh), q_tree (M, n, H, dh), keys (N, H, dh); logits are the sum of the
    two parts' logits (the query projection is linear). A query attends to valid scene
    tokens if its branch is valid; invalid branches get uniform weights.
    Returns (H, A, M, n, N) float32 (heads first). With scene_attention_mix
    (kernels.reference), the plain form that factorised_scene_attention and the kernel sets'
    dropped_scene_attention are tested against.
    """
    agent_logits, tree_logits = scene_attention_logits(q_agent, q_tree, keys, compute_dtype)
    return scene_attention_weights(agent_logits, tree_logits, scene_valid, branch_valid,
                                   mask_value=mask_value)


def factorised_scene_attention(q_agent, q_tree, keys, values, *, scene_valid, branch_valid,
                               compute_dtype=jnp.float32):
    """Scene attention of every (agent, branch, time) query without materialising the
    (A, M, n, H, N) weights; equals scene_attention_mix(scene_attention_probs(...)).

    The logits are a sum agent part + tree part, so the softmax numerator factorises:
    exp(la + lt) = exp(la) * exp(lt) (each stabilised by its own max over valid keys).
    Then out[a, q] = (et[q] @ (ea[a] * v)) / (et[q] @ ea[a]): per head, one (M*n, N) x
    (N, A*(dh+1)) matmul. Invalid branches get the uniform mean of all values, as the
    reference's fully masked rows do. (The normaliser could only underflow if the two
    parts' logit margins summed to > ~87 on every valid key; it is floored, not NaN.)
    Shapes: q_agent (A, H, dh), q_tree (M, n, H, dh), keys/values (N, H, dh),
    scene_valid (N,), branch_valid (M,). Returns (A, M, n, H, dh) float32.
    """
    agents, heads, head_dim = q_agent.shape
    branches, steps = q_tree.shape[:2]
    num_keys = keys.shape[0]
    valid = scene_valid[None, None, :]
    agent_logits = jnp.where(valid, einsum("ahd,khd->hak", q_agent, keys, compute_dtype), -1e30)
    tree_logits = jnp.where(valid, jnp.reshape(einsum("mnhd,khd->hmnk", q_tree, keys,
                                                      compute_dtype),
                                               (heads, branches * steps, num_keys)), -1e30)
    agent_exp = jnp.exp(agent_logits - jnp.max(agent_logits, -1, keepdims=True)) * valid
    tree_exp = jnp.exp(tree_logits - jnp.max(tree_logits, -1, keepdims=True))  # (H, Q, N)
    values_by_head = jnp.transpose(values, (1, 0, 2)).astype(jnp.float32)  # (H, N, dh)
    extended = jnp.concatenate([agent_exp[..., None] * values_by_head[:, None],
                                agent_exp[..., None]], axis=-1)  # (H, A, N, dh + 1)
    extended = jnp.reshape(jnp.transpose(extended, (0, 2, 1, 3)),
                           (heads, num_keys, agents * (head_dim + 1)))
    sums = einsum("hqk,hkc->hqc", tree_exp, extended, compute_dtype)
    sums = jnp.reshape(sums, (heads, branches, steps, agents, head_dim + 1))
    mixed = sums[..., :head_dim] / jnp.maximum(sums[..., head_dim:], 1e-30)
    mixed = jnp.transpose(mixed, (3, 1, 2, 0, 4))  # (A, M, n, H, dh)
    uniform = jnp.mean(values.astype(jnp.float32), axis=0)[None, None, None]  # (1, 1, 1, H, dh)
    return jnp.where(branch_valid[None, :, None, None, None], mixed, uniform)


def branch_causal_probs(q_agent, q_tree, keys, valid, *, mask_value, compute_dtype=jnp.float32,
                        first_step: int = 0):
    """Causal attention weights within ONE branch (vmap over branches).

    q_agent (A, H, dh), q_tree (n_q, H, dh) for query times first_step .. first_step+n_q-1,
    keys (n, H, dh), valid () bool. Query time t attends to key times <= t when the branch
    is valid (else uniform). Returns (A, n_q, H, n) float32.
    """
    agent_logits = einsum("ahd,jhd->ahj", q_agent, keys, compute_dtype)
    tree_logits = einsum("thd,jhd->thj", q_tree, keys, compute_dtype)
    logits = agent_logits[:, None] + tree_logits[None]
    causal = jnp.tri(q_tree.shape[0], keys.shape[0], first_step, dtype=bool)
    return masked_softmax(logits, causal[None, :, None, :] & valid, mask_value)


class AxisAttention(nn.Module):
    """Multi-axis self-attention (paper): over the agent axis, then over the branch axis.

    __call__(x (A, M, n, D), agent_valid (A,), branch_valid (M,), deterministic)
      -> (A, M, n, D). Each axis is one post-norm Transformer layer with a key mask.
    """

    cfg: ModelConfig

    @nn.compact
    def __call__(self, x, agent_valid, branch_valid, deterministic: bool = True):
        c = self.cfg
        agents, branches, steps, dim = x.shape
        layer = lambda name: SelfAttentionLayer(c.num_heads, c.ff_dim, c.dropout,  # noqa: E731
                                                numerics_for(c), c.mask_value, name=name)
        by_agent = jnp.reshape(jnp.transpose(x, (1, 2, 0, 3)), (branches * steps, agents, dim))
        agent_keys = jnp.broadcast_to(agent_valid[None], (branches * steps, agents))
        by_agent = layer("agent_axis")(by_agent, agent_keys, deterministic)
        x = jnp.transpose(jnp.reshape(by_agent, (branches, steps, agents, dim)), (2, 0, 1, 3))
        by_branch = jnp.reshape(jnp.transpose(x, (0, 2, 1, 3)), (agents * steps, branches, dim))
        branch_keys = jnp.broadcast_to(branch_valid[None], (agents * steps, branches))
        by_branch = layer("branch_axis")(by_branch, branch_keys, deterministic)
        return jnp.transpose(jnp.reshape(by_branch, (agents, steps, branches, dim)), (0, 2, 1, 3))


class TrajectoryHead(nn.Module):
    """The reference's trajectory MLP on [scene decoding, ego decoding]: 2D -> hidden (ELU) ->
    steps_per_token * 3, with the first layer applied to the two parts separately
    (layers.PartsLinear) so that the (A, M, n, 2D) concatenation is never written (nor split
    again in the backward pass). Params layer_0 (2D, hidden), layer_1, as MLP's.

    __call__(scene_out (..., D), ego_out (..., D)) -> (..., steps_per_token * 3).
    """

    cfg: ModelConfig

    @nn.compact
    def __call__(self, scene_out, ego_out):
        c, n = self.cfg, numerics_for(self.cfg)
        hidden = PartsLinear(c.traj_decoder_hidden, n, name="layer_0")([scene_out, ego_out])
        return Linear(c.steps_per_token * 3, n, name="layer_1")(jax.nn.elu(hidden))


class Decoder(nn.Module):
    """Agent futures under every ego branch.

    __call__(agent_tokens (A, D), agent_pose (A, 3) present (x, y, heading), agent_valid (A,),
             scene_tokens (N, D), scene_valid (N,), ego_tree (M, T, 6), branch_valid (M,),
             deterministic) -> (M, A, T, 3) (x, y, heading) in the ego frame.
    """

    cfg: ModelConfig

    @nn.compact
    def __call__(self, agent_tokens, agent_pose, agent_valid, scene_tokens, scene_valid,
                 ego_tree, branch_valid, deterministic: bool = True):
        c, n = self.cfg, numerics_for(self.cfg)
        cdt = n.dtype
        branches, steps, _ = ego_tree.shape
        tokens = time_token_count(steps, cfg=c)
        step_features = MLP((c.ego_step_hidden, c.dim), "relu", n,
                            name="ego_step_mlp")(ego_tree)  # (M, T, D)
        time_tokens = jnp.max(jnp.reshape(step_features, (branches, tokens, c.steps_per_token,
                                                          c.dim)), axis=2)  # (M, n, D)
        branch_embedding = step_features[:, steps - 1]  # (M, D)
        time_embedding = self.param("time_embedding", normal_init(),
                                    (c.max_time_tokens, c.dim))
        tree = time_embedding[None, :tokens] + branch_embedding[:, None]  # (M, n, D)
        self.sow("intermediates", "branch_embedding", branch_embedding)
        self.sow("intermediates", "ego_condition_kv", time_tokens)

        def block(name):
            return CrossAttentionBlock(c.num_heads, c.ff_dim, c.dropout, n, name=name)

        def attend_scene(qa, qt, k, v, weights_dropout, deterministic):
            if deterministic:
                # The factorised form never builds the (A, M, n, H, N) weights (planning).
                return factorised_scene_attention(qa, qt, k, v, scene_valid=scene_valid,
                                                  branch_valid=branch_valid, compute_dtype=cdt)
            # Training builds them once (they are dropped out); at rate 0 too, so that the
            # training gradient is the kernel set's whether or not the weights' dropout is on.
            rate = weights_dropout.rate if c.attention_dropout else 0.0
            words = weights_dropout.words() if rate > 0.0 else jnp.zeros((2,), jnp.uint32)
            agent_logits, tree_logits = scene_attention_logits(qa, qt, k, compute_dtype=cdt)
            return n.ops.dropped_scene_attention(
                agent_logits, tree_logits, v, scene_valid, branch_valid, words,
                rate=rate, mask_value=c.mask_value, compute_dtype=cdt)

        def attend_ego_from(first_step):
            per_branch = jax.vmap(lambda qa, qt, k, ok: branch_causal_probs(
                qa, qt, k, ok, mask_value=c.mask_value, compute_dtype=cdt,
                first_step=first_step), in_axes=(None, 0, 0, 0))

            def attend_ego(qa, qt, k, v, weights_dropout, deterministic):
                probs = per_branch(qa, qt, k, branch_valid)  # (M, A, n_q, H, n)
                if c.attention_dropout:
                    probs = weights_dropout(probs, deterministic=deterministic)
                return einsum("mathj,mjhd->amthd", probs, v, cdt)

            return attend_ego

        scene_out = block("scene_block")(agent_tokens, tree, scene_tokens, attend_scene,
                                         deterministic)
        ego_block = block("ego_block")
        if tokens > 1 and deterministic:
            # Time token 0 attends to its branch's token 0 alone (weight exactly 1; uniform
            # over the branch's tokens if the branch is invalid), so without dropout the
            # block's output there is the same for every agent: compute it once per branch.
            first = ego_block(agent_tokens[:1], tree[:, :1], time_tokens,
                              attend_ego_from(0), deterministic)  # (1, M, 1, D)
            rest = ego_block(agent_tokens, tree[:, 1:], time_tokens, attend_ego_from(1),
                             deterministic)  # (A, M, n - 1, D)
            first = jnp.broadcast_to(first, (agent_tokens.shape[0],) + first.shape[1:])
            ego_out = jnp.concatenate([first, rest], axis=2)
        else:  # dropout (on the weights or in the block) differs between agents
            ego_out = ego_block(agent_tokens, tree, time_tokens, attend_ego_from(0),
                                deterministic)
        self.sow("intermediates", "scene_decoding", scene_out)
        self.sow("intermediates", "ego_condition_decoding", ego_out)
        if c.axis_attention:
            ego_out = AxisAttention(c, name="axis_attention")(ego_out, agent_valid, branch_valid,
                                                              deterministic)
        offsets = TrajectoryHead(c, name="trajectory_head")(scene_out, ego_out)
        agents = agent_tokens.shape[0]
        offsets = jnp.reshape(offsets, (agents, branches, steps, 3))
        futures = offsets + agent_pose[:, None, None, :]
        return jnp.transpose(futures, (1, 0, 2, 3))


class EgoHead(nn.Module):
    """Auxiliary ego plan from the ego token: MLP D -> D (ELU) -> steps*3.

    __call__(ego_token (D,)) -> (steps, 3) (x, y, heading).
    """

    cfg: ModelConfig
    steps: int = 80

    @nn.compact
    def __call__(self, ego_token):
        out = MLP((self.cfg.dim, self.steps * 3), "elu", numerics_for(self.cfg),
                  name="mlp")(ego_token)
        return jnp.reshape(out, (self.steps, 3))


__all__ = ["AxisAttention", "Decoder", "EgoHead", "TrajectoryHead", "branch_causal_probs",
           "factorised_scene_attention", "scene_attention_logits", "scene_attention_mix",
           "scene_attention_probs", "time_token_count"]

"""The reference kernel set: every kernel as plain jnp, differentiated by JAX's autodiff.

This is the definition of what each kernel computes; the tuned sets must agree with it
(values and gradients, tests/model/test_kernel_sets.py). No custom derivative rules, so
every JAX transformation works through it, forward mode (jax.jvp, jax.jacfwd,
jax.hessian) included. Matmul operands are cast to `compute_dtype` (float32 or bfloat16;
float64 in gradient checks) and accumulate in float32 (float64 for float64); softmax,
normalisation and dropout scaling stay float32.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from dtpp_jax.model.broadcast import along_last
from dtpp_jax.model.dropout import dropout
from dtpp_jax.model.kernels.common import accumulated_matmul, accumulation_dtype, cast_einsum, gelu

LAYER_NORM_EPS = 1e-5  # PyTorch's default, which the reference model uses


def check_rate(rate: float) -> None:
    """Raise ValueError unless 0 <= rate < 1 (a dropout rate)."""
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"dropout rate {rate} not in [0, 1)")


def dense(x, weight, compute_dtype=jnp.float32):
    """x (..., K) @ weight (K, N) -> (..., N), operands cast to `compute_dtype`, accumulated
    in float32 (float64 for float64). `weight` is shared by every row (and by a vmapped
    batch); gradients come back in the inputs' dtypes."""
    return accumulated_matmul(x.astype(compute_dtype), weight.astype(compute_dtype))


def feed_forward(x, w1, b1, w2, b2, words, rate: float, compute_dtype=jnp.float32):
    """The Transformer FFN  dropout(GELU(x @ w1 + b1)) @ w2 + b2.

    x (..., D); w1 (D, F), b1 (F,), w2 (F, D), b2 (D,); words (2,) uint32 dropout seed
    words (dtpp_jax.model.dropout; ignored when rate == 0); rate in [0, 1). GELU and the
    dropout scaling in float32; the hidden tensor is cast to `compute_dtype` for the second
    matmul. -> (..., D) float32.
    """
    check_rate(rate)
    z = dense(x, w1, compute_dtype) + along_last(b1, x.ndim)
    # dropout scales in float32 (1 / 0.9 rounds to 1.109 in bfloat16); the cast follows.
    hidden = dropout(gelu(z), words, rate).astype(compute_dtype)
    return dense(hidden, w2, compute_dtype) + along_last(b2, x.ndim)


def layer_norm(x, scale, bias, eps: float = LAYER_NORM_EPS):
    """LayerNorm over the last axis as PyTorch computes it (two-pass variance):
    x (..., D) any float dtype, scale (D,), bias (D,) -> (..., D) float32."""
    x = x.astype(jnp.float32)
    mean = jnp.mean(x, axis=-1, keepdims=True)
    centred = x - mean
    var = jnp.mean(centred * centred, axis=-1, keepdims=True)
    normed = centred * jax.lax.rsqrt(var + eps)
    return normed * along_last(scale, x.ndim) + along_last(bias, x.ndim)


def attention_logits(q, k, compute_dtype=jnp.float32):
    """Self-attention logits per head: q (B, Q, H, dh), k (B, K, H, dh) -> (B, H, Q, K)
    float32 (q already scaled)."""
    return cast_einsum("bqhd,bkhd->bhqk", q, k, compute_dtype)


def attention_mix(probs, values, compute_dtype=jnp.float32):
    """Attention weights times values: probs (B, H, Q, K), values (B, K, H, dh)
    -> (B, Q, H, dh) float32."""
    return cast_einsum("bhqk,bkhd->bqhd", probs, values, compute_dtype)


def scene_attention_weights(agent_logits, tree_logits, scene_valid, branch_valid, *,
                            mask_value: float):
    """Softmax weights of every (agent, branch, time) query over the scene tokens.

    agent_logits (H, A, N), tree_logits (H, M, n, N) (the logits of query (a, m, t) are
    their sum); scene_valid (N,), branch_valid (M,) bool. A query attends to the valid scene
    tokens if its branch is valid; rows with no valid key (invalid branches included) are
    uniform, as the reference model's -1e9 mask gives. -> (H, A, M, n, N) float32 (float64
    for float64 logits).
    """
    wide = accumulation_dtype(agent_logits.dtype)
    logits = agent_logits.astype(wide)[:, :, None, None] + tree_logits.astype(wide)[:, None]
    mask = branch_valid[None, None, :, None, None] & scene_valid[None, None, None, None, :]
    return jax.nn.softmax(jnp.where(mask, logits, jnp.asarray(mask_value, wide)), axis=-1)


def scene_attention_mix(probs, values, compute_dtype=jnp.float32):
    """probs (H, A, M, n, N) x values (N, H, dh) -> (A, M, n, H, dh) float32, per head."""
    heads, agents, branches, steps, keys = probs.shape
    flat = jnp.reshape(probs, (heads, agents * branches * steps, keys))
    mixed = cast_einsum("hqk,hkd->qhd", flat, jnp.transpose(values, (1, 0, 2)), compute_dtype)
    return jnp.reshape(mixed, (agents, branches, steps, heads, values.shape[-1]))


def dropped_scene_attention(agent_logits, tree_logits, values, scene_valid, branch_valid, words,
                            *, rate: float, mask_value: float, compute_dtype=jnp.float32):
    """dropout(softmax(logits)) @ values for every (agent, branch, time) query: the
    decoder's scene attention in training.

    agent_logits (H, A, N), tree_logits (H, M, n, N) float32 (logits = their sum); values
    (N, H, dh); scene_valid (N,), branch_valid (M,) bool (see scene_attention_weights);
    words (2,) uint32 dropout seed words; rate in [0, 1); mask_value: the logit of masked
    keys (<= -1e4 gives them weight 0). -> (A, M, n, H, dh) float32.
    """
    check_rate(rate)
    probs = scene_attention_weights(agent_logits, tree_logits, scene_valid, branch_valid,
                                    mask_value=mask_value)
    return scene_attention_mix(dropout(probs, words, rate), values, compute_dtype)


def max_pooled_matmul(x, kernel, compute_dtype=jnp.float32):
    """max over axis 1 of x @ kernel: x (M, A, T, F), kernel (F, I) -> (M, T, I) float32.
    (Autodiff splits the cotangent of exactly tied rows between them.)"""
    return jnp.max(dense(x, kernel, compute_dtype), axis=1)


def mean_over_steps(x):
    """Mean over axis 1: x (M, T, I) -> (M, I)."""
    return jnp.mean(x, axis=1)


__all__ = ["LAYER_NORM_EPS", "attention_logits", "attention_mix", "check_rate", "dense",
           "dropped_scene_attention", "feed_forward", "layer_norm", "max_pooled_matmul",
           "mean_over_steps", "scene_attention_mix", "scene_attention_weights"]

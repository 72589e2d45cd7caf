"""The decoder's scene attention with dropout on its weights, as one function with a
hand-written reverse rule (training only; planning uses the factorised form).

Per head h, with queries q = (agent a, branch m, time t) and scene keys k:
    P = softmax_k(where(mask, la[a, k] + lt[m, t, k], mask_value)),
    D = dropout(P) (the hashed mask of dropout.keep_mask, scaled by 1 / (1 - rate)),
    out = D @ V.
The reverse rule uses  sum_k dP[q, k] P[q, k] = sum_d g[q, d] out[q, d]  (the row sums of
the softmax backward from the small output instead of a pass over the (H, A, M, n, N)
weights), recomputes the keep mask, and keeps P and D for it in the compute dtype.
Autodiff of the plain composition stores P in float32, writes the dropped cotangent and
reads P again for the row sums (~290 MB per pass per stage-2 call at batch 16).

In bfloat16 the softmax is computed in float32, and D is rounded to bfloat16 before the mix
(as the plain form's matmul does); the backward reads P rounded to bfloat16, and the row
sums above use the rounded D (relative differences ~2**-8 per weight). In float32 the rule
equals autodiff of the plain form to rounding.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from dtpp_jax.model.dense_grad import accumulated_matmul, accumulation_dtype, kept_transpose
from dtpp_jax.model.dropout import keep_mask


def dropped_scene_attention(agent_logits, tree_logits, values, scene_valid, branch_valid, words,
                            *, rate: float, mask_value: float, compute_dtype=jnp.float32):
    """dropout(softmax(logits)) @ values for every (agent, branch, time) query.

    agent_logits (H, A, N), tree_logits (H, M, n, N) float32 (logits = their sum, the query
    projection being linear); values (N, H, dh); scene_valid (N,), branch_valid (M,) bool
    (a query attends to valid keys if its branch is valid, else uniformly to all);
    words (2,) uint32 dropout seed words; rate in [0, 1).
    Returns (A, M, n, H, dh) float32. Same weights and mask as
    scene_attention_mix(dropout(scene_attention_probs(...), words, rate), values).
    """
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"dropout rate {rate} not in [0, 1)")
    return _dropped_mix(agent_logits, tree_logits, values, scene_valid, branch_valid, words,
                        float(rate), float(mask_value), jnp.dtype(compute_dtype))


def _logits(agent_logits, tree_logits, scene_valid, branch_valid, mask_value):
    """(H, A, M, n, N) masked logits (float32, or float64 for float64 parts) and the mask."""
    wide = accumulation_dtype(agent_logits.dtype)
    logits = agent_logits.astype(wide)[:, :, None, None, :] + tree_logits.astype(wide)[:, None]
    mask = branch_valid[None, None, :, None, None] & scene_valid[None, None, None, None, :]
    return jnp.where(mask, logits, jnp.asarray(mask_value, wide)), mask


def _transposed(x, perm):
    """A matmul operand's transpose: in bfloat16 a kept copy (so that the dot stays in the
    bfloat16 matmul library, see dense_grad.kept_transpose); in float32 XLA's own dot folds
    a plain transpose."""
    return kept_transpose(x, perm) if x.dtype == jnp.bfloat16 else jnp.transpose(x, perm)


def _by_head(x):
    """(A, M, n, H, d) -> (H, A*M*n, d)."""
    agents, branches, steps, heads, dim = x.shape
    return jnp.reshape(_transposed(x, (3, 0, 1, 2, 4)), (heads, agents * branches * steps, dim))


def _forward(agent_logits, tree_logits, values, scene_valid, branch_valid, words, rate,
             mask_value, compute_dtype):
    logits, _ = _logits(agent_logits, tree_logits, scene_valid, branch_valid, mask_value)
    row_max = jnp.max(logits, axis=-1, keepdims=True)
    exp = jnp.exp(logits - row_max)
    row_sum = jnp.sum(exp, axis=-1, keepdims=True)
    keep = keep_mask(logits.shape, words, rate)
    scale = np.asarray(1.0 / (1.0 - rate), logits.dtype)
    probs = exp / row_sum
    dropped = jnp.where(keep, probs * scale, 0.0).astype(compute_dtype)
    heads, agents, branches, steps, keys = logits.shape
    flat = jnp.reshape(dropped, (heads, agents * branches * steps, keys))
    values_by_head = _transposed(values.astype(compute_dtype), (1, 0, 2))  # (H, N, dh)
    mixed = accumulated_matmul(flat, values_by_head)  # (H, Q, dh)
    out = jnp.reshape(jnp.transpose(mixed, (1, 0, 2)),
                      (agents, branches, steps, heads, values.shape[-1]))
    # The weights are kept for the backward in the compute dtype (bfloat16: half the bytes
    # of float32, and cheaper than recomputing them from the logits).
    return out, (probs.astype(compute_dtype), flat, values_by_head)


@functools.partial(jax.custom_vjp, nondiff_argnums=(6, 7, 8))
def _dropped_mix(agent_logits, tree_logits, values, scene_valid, branch_valid, words, rate,
                 mask_value, compute_dtype):
    return _forward(agent_logits, tree_logits, values, scene_valid, branch_valid, words, rate,
                    mask_value, compute_dtype)[0]


def _dropped_mix_fwd(agent_logits, tree_logits, values, scene_valid, branch_valid, words, rate,
                     mask_value, compute_dtype):
    out, (probs, flat, values_by_head) = _forward(
        agent_logits, tree_logits, values, scene_valid, branch_valid, words, rate, mask_value,
        compute_dtype)
    residuals = (scene_valid, branch_valid, words, probs, flat, values_by_head, out,
                 jnp.zeros((0,), agent_logits.dtype), jnp.zeros((0,), tree_logits.dtype),
                 jnp.zeros((0,), values.dtype))
    return out, residuals


def _dropped_mix_bwd(rate, mask_value, compute_dtype, residuals, g):
    (scene_valid, branch_valid, words, probs, flat, values_by_head, out, agent_dtype,
     tree_dtype, values_dtype) = residuals
    heads, queries, keys = flat.shape
    wide = accumulation_dtype(probs.dtype)
    # Row sums of the softmax backward from the output: sum_k dD D = sum_d g out.
    delta = jnp.transpose(jnp.sum(g * out, axis=-1), (3, 0, 1, 2))[..., None]  # (H, A, M, n, 1)
    g_by_head = _by_head(g.astype(compute_dtype))  # (H, Q, dh)
    d_dropped = accumulated_matmul(g_by_head, _transposed(values_by_head, (0, 2, 1)))
    d_dropped = jnp.reshape(d_dropped, probs.shape)  # (H, A, M, n, N)
    keep = keep_mask(probs.shape, words, rate)
    d_probs = jnp.where(keep, d_dropped * np.asarray(1.0 / (1.0 - rate), wide), 0.0)
    mask = branch_valid[None, None, :, None, None] & scene_valid[None, None, None, None, :]
    d_logits = jnp.where(mask, probs.astype(wide) * (d_probs - delta), 0.0)
    d_agent = jnp.sum(d_logits, axis=(2, 3)).astype(agent_dtype.dtype)  # (H, A, N)
    d_tree = jnp.sum(d_logits, axis=1).astype(tree_dtype.dtype)  # (H, M, n, N)
    # dV = D^T g, as (g^T D)^T so that both operands are row-major (dense_grad).
    d_values_t = accumulated_matmul(_transposed(g_by_head, (0, 2, 1)), flat)  # (H, dh, N)
    d_values = jnp.transpose(jax.lax.optimization_barrier(d_values_t), (2, 0, 1))
    return (d_agent, d_tree, d_values.astype(values_dtype.dtype), None, None, None)


_dropped_mix.defvjp(_dropped_mix_fwd, _dropped_mix_bwd)

__all__ = ["dropped_scene_attention"]

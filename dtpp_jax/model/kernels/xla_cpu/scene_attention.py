"""The decoder's scene attention with dropout on its weights, as one function with a
hand-written reverse rule (training; planning uses the factorised form in the decoder).

Per head h, with queries q = (agent a, branch m, time t) and scene keys k:
    P = softmax_k(where(mask, la[a, k] + lt[m, t, k], mask_value)),
    D = dropout(P) (the hashed mask of dropout.keep_mask, scaled by 1 / (1 - rate)),
    out = D @ V.
The (H, A, M, n, N) logits are never built: exp(la + lt - ma - mt) = exp(la - ma) exp(lt - mt)
(each part stabilised by its own max over the valid keys), so P is the product of two small
factors divided by row sums that are one small matmul per head; the forward writes only D,
in the compute dtype, for the mix (and for dV = D^T g). The reverse rule recomputes P from
the factors and the keep mask from its hash, and takes the softmax backward's row sums as
sum_k dP[q, k] P[q, k] = sum_d g[q, d] out[q, d]  (from the small output).
Autodiff of the reference composition (kernels.reference.dropped_scene_attention) instead
writes the logits, P in float32 and the dropped cotangent, and reads P again for the row sums.

In bfloat16 the softmax and its backward are float32; D is rounded to bfloat16 before the mix
(as the reference's matmul does), so the row sums above use the rounded D (relative
differences ~2**-8 per weight). In float32 the rule equals autodiff of the reference to
rounding. The factorisation is exact unless every valid key of a row has la - ma + lt - mt
below ~-87 (float32 underflow; see _softmax_factors).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from dtpp_jax.model.dropout import keep_mask
from dtpp_jax.model.kernels.common import accumulated_matmul, accumulation_dtype
from dtpp_jax.model.kernels.reference import check_rate
from dtpp_jax.model.kernels.xla_cpu.matmul import kept_transpose


def dropped_scene_attention(agent_logits, tree_logits, values, scene_valid, branch_valid, words,
                            *, rate: float, mask_value: float, compute_dtype=jnp.float32):
    """dropout(softmax(logits)) @ values for every (agent, branch, time) query.

    agent_logits (H, A, N), tree_logits (H, M, n, N) float32 (logits = their sum, the query
    projection being linear); values (N, H, dh); scene_valid (N,), branch_valid (M,) bool
    (a query attends to valid keys if its branch is valid, else uniformly to all);
    words (2,) uint32 dropout seed words; rate in [0, 1); mask_value <= -1e4 (masked keys get
    weight exactly 0, fully masked rows uniform weights, as masked_softmax gives).
    Returns (A, M, n, H, dh) float32: kernels.reference.dropped_scene_attention.
    """
    check_rate(rate)
    if mask_value > -1e4:
        raise ValueError(f"mask_value {mask_value}: masked keys get weight 0 here, which "
                         "equals the masked softmax only for mask_value <= -1e4")
    return _dropped_mix(agent_logits, tree_logits, values, scene_valid, branch_valid, words,
                        float(rate), jnp.dtype(compute_dtype))


def _softmax_factors(agent_logits, tree_logits, scene_valid, branch_valid):
    """The weights' factors: P = where(ok, ea * et * inv_sum, 1 / N) (see _weights).

    exp(la + lt - c) = exp(la - ma) exp(lt - mt) with c = ma + mt, each part stabilised by
    its own max over the valid keys, so the (H, A, M, n, N) logits are never built; the row
    sums are the (A, N) x (N, M*n) matmul of the two factors per head, in float32 or wider.
    Exact unless every valid key of a row has la - ma + lt - mt < -87 (float32 underflow):
    then the sum is floored and the row's weights are ~0 (not NaN). Rows of invalid branches,
    or without any valid key, are uniform, as masked_softmax's are.
    Returns ea (H, A, 1, 1, N), et (H, 1, M, n, N), inv_sum (H, A, M, n, 1), ok (1, 1, M, 1, 1).
    """
    wide = accumulation_dtype(agent_logits.dtype)
    la, lt = agent_logits.astype(wide), tree_logits.astype(wide)
    valid = scene_valid[None, None, :]
    fill = jnp.asarray(jnp.finfo(wide).min, wide)
    ma = jnp.max(jnp.where(valid, la, fill), axis=-1, keepdims=True)
    valid_tree = scene_valid[None, None, None, :]
    mt = jnp.max(jnp.where(valid_tree, lt, fill), axis=-1, keepdims=True)
    ea = jnp.where(valid, jnp.exp(la - ma), 0.0)  # (H, A, N)
    et = jnp.where(valid_tree, jnp.exp(lt - mt), 0.0)  # (H, M, n, N)
    sums = jnp.einsum("hak,hmnk->hamn", ea, et, preferred_element_type=wide,
                      precision=jax.lax.Precision.HIGHEST)
    inv_sum = 1.0 / jnp.maximum(sums, jnp.finfo(wide).tiny)[..., None]
    ok = (branch_valid & jnp.any(scene_valid))[None, None, :, None, None]
    return ea[:, :, None, None, :], et[:, None], inv_sum, ok


def _weights(factors):
    """(H, A, M, n, N) softmax weights from _softmax_factors (one fused elementwise pass)."""
    ea, et, inv_sum, ok = factors
    return jnp.where(ok, ea * et * inv_sum, jnp.asarray(1.0 / ea.shape[-1], ea.dtype))


def _dropped(x, words, rate: float):
    """x (H, A, M, n, N) with the hashed keep mask applied and kept entries scaled by
    1 / (1 - rate), in x's dtype; x itself when rate == 0 (no mask is hashed)."""
    if rate == 0.0:
        return x
    keep = keep_mask(x.shape, words, rate)
    return jnp.where(keep, x * np.asarray(1.0 / (1.0 - rate), x.dtype), 0.0)


def _transposed(x, perm):
    """A matmul operand's transpose: in bfloat16 a kept copy (so that the dot stays in the
    bfloat16 matmul library, see matmul.kept_transpose); in float32 XLA's own dot folds
    a plain transpose."""
    return kept_transpose(x, perm) if x.dtype == jnp.bfloat16 else jnp.transpose(x, perm)


def _by_head(x):
    """(A, M, n, H, d) -> (H, A*M*n, d)."""
    agents, branches, steps, heads, dim = x.shape
    return jnp.reshape(_transposed(x, (3, 0, 1, 2, 4)), (heads, agents * branches * steps, dim))


def _forward(agent_logits, tree_logits, values, scene_valid, branch_valid, words, rate,
             compute_dtype):
    factors = _softmax_factors(agent_logits, tree_logits, scene_valid, branch_valid)
    probs = _weights(factors)
    dropped = _dropped(probs, words, rate).astype(compute_dtype)
    heads, agents, branches, steps, keys = probs.shape
    flat = jnp.reshape(dropped, (heads, agents * branches * steps, keys))
    values_by_head = _transposed(values.astype(compute_dtype), (1, 0, 2))  # (H, N, dh)
    mixed = accumulated_matmul(flat, values_by_head)  # (H, Q, dh)
    out = jnp.reshape(jnp.transpose(mixed, (1, 0, 2)),
                      (agents, branches, steps, heads, values.shape[-1]))
    return out, (factors, flat, values_by_head)


@functools.partial(jax.custom_vjp, nondiff_argnums=(6, 7))
def _dropped_mix(agent_logits, tree_logits, values, scene_valid, branch_valid, words, rate,
                 compute_dtype):
    return _forward(agent_logits, tree_logits, values, scene_valid, branch_valid, words, rate,
                    compute_dtype)[0]


def _dropped_mix_fwd(agent_logits, tree_logits, values, scene_valid, branch_valid, words, rate,
                     compute_dtype):
    out, (factors, flat, values_by_head) = _forward(
        agent_logits, tree_logits, values, scene_valid, branch_valid, words, rate, compute_dtype)
    residuals = (factors, words, flat, values_by_head, out,
                 jnp.zeros((0,), agent_logits.dtype), jnp.zeros((0,), tree_logits.dtype),
                 jnp.zeros((0,), values.dtype))
    return out, residuals


def _dropped_mix_bwd(rate, compute_dtype, residuals, g):
    factors, words, flat, values_by_head, out, agent_dtype, tree_dtype, values_dtype = residuals
    probs = _weights(factors)  # recomputed: products of the small factors
    wide = probs.dtype
    # Row sums of the softmax backward from the output: sum_k dD D = sum_d g out.
    delta = jnp.transpose(jnp.sum(g * out, axis=-1), (3, 0, 1, 2))[..., None]  # (H, A, M, n, 1)
    g_by_head = _by_head(g.astype(compute_dtype))  # (H, Q, dh)
    d_dropped = accumulated_matmul(g_by_head, _transposed(values_by_head, (0, 2, 1)))
    d_dropped = jnp.reshape(d_dropped, probs.shape)  # (H, A, M, n, N)
    d_probs = _dropped(d_dropped.astype(wide), words, rate)
    # Zero where a key is invalid (probs is 0 there) and on uniform rows (constant weights).
    d_logits = jnp.where(factors[3], probs * (d_probs - delta), 0.0)
    d_agent = jnp.sum(d_logits, axis=(2, 3)).astype(agent_dtype.dtype)  # (H, A, N)
    d_tree = jnp.sum(d_logits, axis=1).astype(tree_dtype.dtype)  # (H, M, n, N)
    # dV = D^T g, as (g^T D)^T so that both operands are row-major (see matmul).
    d_values_t = accumulated_matmul(_transposed(g_by_head, (0, 2, 1)), flat)  # (H, dh, N)
    d_values = jnp.transpose(jax.lax.optimization_barrier(d_values_t), (2, 0, 1))
    return (d_agent, d_tree, d_values.astype(values_dtype.dtype), None, None, None)


_dropped_mix.defvjp(_dropped_mix_fwd, _dropped_mix_bwd)

__all__ = ["dropped_scene_attention"]

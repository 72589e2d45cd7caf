"""Tuned matmuls for XLA:CPU: a weight matmul with a hand-written reverse rule, a batched
matmul whose backward dots are row-major, and the encoder attention's two einsums in bfloat16.

`dense` computes dx = g @ W^T and dW = x^T @ g with both operands in the compute dtype and
float32 accumulation, as the forward does. Autodiff instead (a) builds dW of a matmul vmapped
over samples as one dot contracting two transposed copies, which XLA:CPU runs outside its
matmul library, and (b) in bfloat16 runs every backward dot in float32 (the cotangent of a
float32 output is float32).

Under `jax.vmap` a custom VJP's backward is vmapped too, which would turn dW into one small
dot per sample plus a sum. `weight_gradient` therefore has its own batching rule: a vmapped
axis that the weight does not have is folded into the contraction (one long dot); one that
the weight has (e.g. an ensemble) keeps one gradient per element. Nested vmaps fold level by
level.

XLA:CPU folds a plain transpose into the dot that consumes it, and its bfloat16 matmul
library (YNNPACK) takes only row-major operands, so such a bfloat16 dot is run by XLA itself
in float32 on converted copies. `kept_transpose` writes a transpose so that XLA keeps it a
copy of its own, and the dot stays in the library.

Reverse mode only (jax.grad, jax.vjp, jax.jacrev, and jax.grad of a gradient): forward mode
through a jax.custom_vjp raises. The reference set (kernels.reference) has no such limit.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import custom_batching

from dtpp_jax.model.kernels.common import accumulated_matmul, accumulation_dtype, cast_einsum


def _folded(x):
    """(..., F) -> (rows, F): every leading axis becomes a row."""
    return jnp.reshape(x, (-1, x.shape[-1]))


@jax.custom_vjp
def weight_gradient(x, g, weight):
    """sum over all leading axes of x^T g: x (..., K), g (..., N) -> (K, N) float32.

    `weight` (K, N) is read only for its batching: a vmap axis that the weight does not
    have is summed over (folded into the contraction); one it has is kept. Differentiable
    in reverse mode (so jax.grad of a gradient works through `dense`).
    """
    return _folded_weight_gradient(x, g, weight)


def _transposed_copy(a):
    """a (..., R, F) -> its last two axes swapped (..., F, R), kept a copy of its own.

    XLA:CPU folds a plain transpose into the dot that consumes it (as a contracting
    dimension), and its matmul library (YNNPACK) takes only row-major operands, so such a dot
    is run by XLA itself in float32 (bfloat16 operands converted); see kept_transpose."""
    n = a.ndim
    return kept_transpose(a, (*range(n - 2), n - 1, n - 2))


def _small_factor(n: int):
    """The smallest p in [2, 16) with n = p * m, m >= 2; None if there is none."""
    return next((p for p in range(2, 16) if n % p == 0 and n >= 2 * p), None)


def kept_transpose(a, perm):
    """jnp.transpose(a, perm) written so that XLA keeps it a copy of its own instead of
    folding it into the consuming dot: the first moved axis with a factor p below 16 is split
    in two, (..., p, n / p, ...), before the transpose, and the result reshaped back.

    Why: a bfloat16 dot whose operand is a folded transpose is not one the matmul library
    takes in bfloat16, and XLA:CPU then runs it in float32 on converted copies (the weight
    gradients, the decoder's value mix and the encoder's attention did). Falls back to the
    plain transpose when no moved axis has such a factor."""
    factors = [_small_factor(n) if perm[i] != i else None for i, n in enumerate(a.shape)]
    axis = next((i for i, p in enumerate(factors) if p is not None), None)
    if axis is None:
        return jnp.transpose(a, perm)
    size, p = a.shape[axis], factors[axis]
    split = jnp.reshape(a, a.shape[:axis] + (p, size // p) + a.shape[axis + 1:])
    # Axis j of `a` is axis j (j < axis), (axis, axis + 1) (j == axis) or j + 1 of `split`.
    expanded = []
    for j in perm:
        expanded += [axis, axis + 1] if j == axis else [j if j < axis else j + 1]
    return jnp.reshape(jnp.transpose(split, expanded), tuple(a.shape[j] for j in perm))


def _rows_transposed(a):
    """a (..., F) -> (F, rows), every leading axis a row, as a kept copy (see kept_transpose).

    For three or more axes the leading axis is kept as is and only the middle ones merged,
    (d0, rest, F) -> (F, d0, rest): XLA:CPU's loop emitter is several times slower on a
    transpose whose input reshape both merges and splits axes (e.g. (16, 10, 30, 8, 256)
    read as (2, 19200, 256)), which folding first and then splitting the rows produces."""
    if a.ndim <= 2:
        return _transposed_copy(_folded(a))
    by_lead = jnp.reshape(a, (a.shape[0], -1, a.shape[-1]))
    return jnp.reshape(jnp.transpose(by_lead, (2, 0, 1)), (a.shape[-1], -1))


@custom_batching.custom_vmap
def _folded_weight_gradient(x, g, weight):
    del weight
    if x.dtype != jnp.bfloat16 or g.dtype != jnp.bfloat16:
        # float32: XLA's own dot takes the transposed operand directly, faster than a copy
        # plus the library's dot.
        return accumulated_matmul(_folded(x).T, _folded(g))
    # Transpose the narrower operand (fewer bytes to copy).
    if x.shape[-1] <= g.shape[-1]:
        return accumulated_matmul(_rows_transposed(x), _folded(g))
    # dW^T = g^T x, transposed back: the barrier stops XLA from folding that transpose into
    # the dot (the folded bfloat16 form fails at run time: "Unsupported element type").
    transposed = accumulated_matmul(_rows_transposed(g), _folded(x))
    return jax.lax.optimization_barrier(transposed).T


@_folded_weight_gradient.def_vmap
def _weight_gradient_vmap(axis_size, in_batched, x, g, weight):
    x_batched, g_batched, weight_batched = in_batched
    x = x if x_batched else jnp.broadcast_to(x, (axis_size,) + x.shape)
    g = g if g_batched else jnp.broadcast_to(g, (axis_size,) + g.shape)
    if weight_batched:  # one gradient per element of the axis
        per_element = jnp.einsum("brk,brn->bkn", jnp.reshape(x, (axis_size, -1, x.shape[-1])),
                                 jnp.reshape(g, (axis_size, -1, g.shape[-1])),
                                 preferred_element_type=accumulation_dtype(x.dtype))
        return per_element, True
    # A shared weight: the axis is just more rows. Calling the function again lets an
    # enclosing vmap fold its own axis the same way.
    return _folded_weight_gradient(x, g, weight), False


def _weight_gradient_fwd(x, g, weight):
    return _folded_weight_gradient(x, g, weight), (x, g, weight)


def _weight_gradient_bwd(residuals, cotangent):
    # d(x^T g) = dx^T g + x^T dg: the cotangent (K, N) maps back row by row.
    x, g, weight = residuals
    c = cotangent.astype(x.dtype)
    grad_x = accumulated_matmul(g, c.T).astype(x.dtype)
    grad_g = accumulated_matmul(x, c).astype(g.dtype)
    return grad_x, grad_g, jnp.zeros_like(weight)


weight_gradient.defvjp(_weight_gradient_fwd, _weight_gradient_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def dense(x, weight, compute_dtype=jnp.float32):
    """x (..., K) @ weight (K, N) -> (..., N) float32, operands cast to `compute_dtype`
    (float32 or bfloat16), float32 accumulation. Gradients: see the module docstring."""
    return _forward(x, weight, compute_dtype)[0]


def _forward(x, weight, compute_dtype):
    """x @ weight (any matmul ranks) on compute-dtype operands -> (f32 output, operands)."""
    xc, wc = x.astype(compute_dtype), weight.astype(compute_dtype)
    return accumulated_matmul(xc, wc), (xc, wc)


def _matmul_fwd(x, weight, compute_dtype):
    """Forward rule of dense and batched_matmul: the output and the compute-dtype operands."""
    out, (xc, wc) = _forward(x, weight, compute_dtype)
    # Empty arrays carry the input dtypes (residuals must be arrays).
    return out, (xc, wc, jnp.zeros((0,), x.dtype), jnp.zeros((0,), weight.dtype))


def _dense_bwd(compute_dtype, residuals, g):
    xc, wc, x_dtype, weight_dtype = residuals
    gc = g.astype(compute_dtype)
    grad_x = accumulated_matmul(gc, wc.T)
    grad_w = weight_gradient(xc, gc, wc)
    return grad_x.astype(x_dtype.dtype), grad_w.astype(weight_dtype.dtype)


dense.defvjp(_matmul_fwd, _dense_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def batched_matmul(a, b, compute_dtype=jnp.float32):
    """a (H, Q, N) @ b (H, N, D) -> (H, Q, D) float32 per leading index (e.g. attention
    weights times values per head), operands cast to `compute_dtype`, float32 accumulation.

    Used in bfloat16 by the encoder attention (attention_logits, attention_mix). Reverse
    rule: da = g @ b^T and db = (g^T @ a)^T, g^T being a kept transposed copy of the small
    cotangent; autodiff's db = a^T g would convert the large `a` to float32 for XLA's own
    dot. No weights are shared, so vmap batches it like any matmul."""
    return _forward(a, b, compute_dtype)[0]


def _batched_bwd(compute_dtype, residuals, g):
    ac, bc, a_dtype, b_dtype = residuals
    gc = g.astype(compute_dtype)
    grad_a = jnp.einsum("hqd,hnd->hqn", gc, bc,
                        preferred_element_type=accumulation_dtype(gc.dtype))
    grad_b_t = accumulated_matmul(_transposed_copy(gc), ac)
    grad_b = jnp.swapaxes(jax.lax.optimization_barrier(grad_b_t), -1, -2)
    return grad_a.astype(a_dtype.dtype), grad_b.astype(b_dtype.dtype)


batched_matmul.defvjp(_matmul_fwd, _batched_bwd)


def _canonical_attention(lhs, rhs, compute_dtype):
    """(B, H, Q, X) @ (B, H, X, Y) -> (B, H, Q, Y) as one batched_matmul over B * H."""
    batch, heads = lhs.shape[:2]
    flat = lambda x: jnp.reshape(x, (batch * heads,) + x.shape[2:])  # noqa: E731
    out = batched_matmul(flat(lhs), flat(rhs), compute_dtype)
    return jnp.reshape(out, (batch, heads) + out.shape[1:])


def attention_logits(q, k, compute_dtype=jnp.float32):
    """Self-attention logits per head: q (B, Q, H, dh), k (B, K, H, dh) -> (B, H, Q, K)
    float32. In bfloat16 a batched_matmul over (B * H) on kept copies in canonical order
    (written as an einsum, XLA folds the head transposes into the dot and runs it in
    float32); in float32 the einsum."""
    if jnp.dtype(compute_dtype) != jnp.bfloat16:
        return cast_einsum("bqhd,bkhd->bhqk", q, k, compute_dtype)
    lhs = kept_transpose(q.astype(compute_dtype), (0, 2, 1, 3))  # (B, H, Q, dh)
    rhs = kept_transpose(k.astype(compute_dtype), (0, 2, 3, 1))  # (B, H, dh, K)
    return _canonical_attention(lhs, rhs, compute_dtype)


def attention_mix(probs, values, compute_dtype=jnp.float32):
    """Attention weights times values: probs (B, H, Q, K), values (B, K, H, dh)
    -> (B, Q, H, dh) float32; bfloat16 as in attention_logits."""
    if jnp.dtype(compute_dtype) != jnp.bfloat16:
        return cast_einsum("bhqk,bkhd->bqhd", probs, values, compute_dtype)
    rhs = kept_transpose(values.astype(compute_dtype), (0, 2, 1, 3))  # (B, H, K, dh)
    out = _canonical_attention(probs.astype(compute_dtype), rhs, compute_dtype)
    return jnp.transpose(out, (0, 2, 1, 3))


__all__ = ["attention_logits", "attention_mix", "batched_matmul", "dense", "kept_transpose",
           "weight_gradient"]

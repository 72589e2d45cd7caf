"""x @ W with a hand-written reverse rule, for the training step's speed on XLA:CPU.

Autodiff of a matmul vmapped over the batch is slow on XLA:CPU: the weight gradient is one
dot contracting the (batch, rows) axes of two transposed copies, run outside the fast
matmul library, and in bfloat16 mode every backward dot is float32 (the cotangent of a
float32 output is float32). The rule here computes
  dx = g @ W^T and dW = x^T @ g
with both operands in the compute dtype and float32 accumulation, as the forward does.

Under `jax.vmap` a custom VJP's backward is vmapped too, which would turn dW into one small
dot per sample plus a sum. `weight_gradient` has its own batching rule: when the weight is
shared across the vmapped axis it folds that axis into the contraction (one long dot, no
per-sample copies); when the weight itself is batched (e.g. vmapped over parameters) it
returns one gradient per element. Nested vmaps fold level by level.

Reverse mode only (jax.grad, jax.vjp, jax.jacrev, and jax.grad of a gradient); forward mode
(jax.jvp, jax.jacfwd, jax.hessian) through these matmuls is not supported, as for any
jax.custom_vjp.
Measured on the 2-core CPU, gradient of a vmapped FFN (16 x 2400 rows, 256 -> 1024 -> 256):
float32 2.54 -> 1.04 s, bfloat16 2.44 -> 0.72 s against autodiff. In bfloat16 the weight
gradient's dot runs in the matmul library on an explicit transposed copy of its narrower
operand (`_rows_transposed`): the reference-size bfloat16 training step 3.85 -> 3.38 s
(in-process A/B, batch 16), and 3.83 -> 3.62 s more once that copy read its (batch, ...)
operand through a merge-only reshape.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import custom_batching


def accumulation_dtype(dtype):
    """The matmul accumulation dtype for operands of `dtype`: float32, or float64 for float64
    operands (gradient checks with jax_enable_x64)."""
    return jnp.promote_types(dtype, jnp.float32)


def accumulated_matmul(a, b):
    """a @ b (jnp.matmul ranks) accumulated and returned in accumulation_dtype(a.dtype)."""
    return jnp.matmul(a, b, preferred_element_type=accumulation_dtype(a.dtype))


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
    (d0, rest, F) -> (F, d0, rest): XLA:CPU's loop emitter is ~10x slower on a transpose
    whose input reshape both merges and splits axes (e.g. (16, 10, 30, 8, 256) seen as
    (2, 19200, 256): 78-89 ms against 8-12 ms on one core for 19.6 MB), which folding first
    and then splitting the rows produced."""
    if a.ndim <= 2:
        return _transposed_copy(_folded(a))
    by_lead = jnp.reshape(a, (a.shape[0], -1, a.shape[-1]))
    return jnp.reshape(jnp.transpose(by_lead, (2, 0, 1)), (a.shape[-1], -1))


@custom_batching.custom_vmap
def _folded_weight_gradient(x, g, weight):
    del weight
    if x.dtype != jnp.bfloat16 or g.dtype != jnp.bfloat16:
        # float32: XLA's own dot takes the transposed operand directly, faster than a copy
        # plus the library's dot (reference-size training step 5.2 vs 5.9 s).
        return accumulated_matmul(_folded(x).T, _folded(g))
    # Transpose the narrower operand (fewer bytes to copy). (Splitting the long contraction
    # into row chunks, one batched dot and a sum, made the training step 19 % slower.)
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

    For bfloat16 (the encoder attention and decoder.scene_attention_mix use it only then;
    training's scene attention is dropped_attention, with its own reverse rule). Reverse rule:
    da = g @ b^T and db = (g^T @ a)^T, g^T being a transposed copy of the small cotangent;
    autodiff's db = a^T g would convert the large `a` to float32 for XLA's own dot. (In
    scene_attention_mix XLA still runs da in float32: its g arrives transposed; a kept copy of
    the mix's output fixes that but did not speed up the training step when the training step
    used the mix.)
    No weights are shared, so vmap batches it like any matmul."""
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

__all__ = ["accumulated_matmul", "accumulation_dtype", "batched_matmul", "dense",
           "kept_transpose", "weight_gradient"]

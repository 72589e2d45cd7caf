"""The cost network's max over agents of a linear layer, and its mean over time steps, in the
forms XLA:CPU runs well.

`max_pooled_matmul`: autodiff of max(x @ W) builds an (M*A*T, I) transposed copy for the
backward pass; the rule here sends the cotangent to the first maximising row and computes
the kernel gradient with matmul.weight_gradient (folded over a vmapped batch). The only ties
in the model are the identical rows of invalid agents (zeroed inputs): the kernel gradient
is the same, and those rows' cotangents reach the same parameters through identical paths,
so every parameter gradient equals autodiff's (the input gradient of tied rows is split
differently). The forward keeps the reduction out of the matmul's fusion (fused, XLA:CPU ran
it several times slower).

`mean_over_steps`: XLA:CPU's reduction over a non-minor axis of this shape is erratic across
compiler options; a chain of T slice additions fuses into one pass under every option.

Reverse mode only (custom_vjp), as the set's other kernels.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from dtpp_jax.model.kernels.common import cast_einsum
from dtpp_jax.model.kernels.xla_cpu.matmul import dense, weight_gradient


def _max_pooled_forward(x, kernel, compute_dtype):
    projected = dense(x, kernel, compute_dtype)
    # Keeps XLA:CPU from fusing the reduction into the matmul.
    projected = jax.lax.optimization_barrier(projected)
    return jnp.max(projected, axis=1), jnp.argmax(projected, axis=1).astype(jnp.int32)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def max_pooled_matmul(x, kernel, compute_dtype=jnp.float32):
    """max over axis 1 of x @ kernel: x (M, A, T, F), kernel (F, I) -> (M, T, I) float32;
    the cotangent goes to the first maximising row (module docstring)."""
    return _max_pooled_forward(x, kernel, compute_dtype)[0]


def _max_pooled_fwd(x, kernel, compute_dtype):
    out, winner = _max_pooled_forward(x, kernel, compute_dtype)
    return out, (x, kernel, winner)


def _max_pooled_bwd(compute_dtype, residuals, g):
    x, kernel, winner = residuals
    rows = jax.lax.broadcasted_iota(jnp.int32, (1, x.shape[1], 1, 1), 1)
    spread = jnp.where(rows == winner[:, None], g[:, None], 0.0)  # (M, A, T, I)
    grad_kernel = weight_gradient(x.astype(compute_dtype), spread.astype(compute_dtype), kernel)
    grad_x = cast_einsum("mati,fi->matf", spread, kernel, compute_dtype)
    return grad_x.astype(x.dtype), grad_kernel.astype(kernel.dtype)


max_pooled_matmul.defvjp(_max_pooled_fwd, _max_pooled_bwd)


def mean_over_steps(x):
    """Mean over axis 1 of x (M, T, I) -> (M, I), summed as a chain of T slice additions;
    the gradient is the plain mean's."""
    return _chained_mean(x, x.shape[1])


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def _chained_mean(x, steps: int):
    x = jax.lax.optimization_barrier(x)  # keeps the producer's reduction out of the chain
    total = x[:, 0]
    for step in range(1, steps):
        total = total + x[:, step]
    return total * (1.0 / steps)


def _chained_mean_fwd(x, steps):
    return _chained_mean(x, steps), None


def _chained_mean_bwd(steps, _, g):
    return (jnp.broadcast_to(g[:, None] * (1.0 / steps), (g.shape[0], steps) + g.shape[1:]),)


_chained_mean.defvjp(_chained_mean_fwd, _chained_mean_bwd)

__all__ = ["max_pooled_matmul", "mean_over_steps"]

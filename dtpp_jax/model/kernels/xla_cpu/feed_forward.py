"""The Transformer FFN  y = dropout(GELU(x W1 + b1)) W2 + b2  with a hand-written reverse rule.

The FFN's (rows, ff) hidden tensors are the largest activations of the training step, which
is bound by memory traffic on a CPU. Autodiff of the layer-by-layer form keeps the GELU
output in float32, reads it again for the dropout, and rebuilds GELU's derivative from
several saved tensors. This rule saves the compute-dtype input, the pre-activation z
(float32) and the dropped-out hidden tensor in the compute dtype (what the second matmul
reads anyway), recomputes the dropout mask from its hash (dtpp_jax.model.dropout) and
computes dz = dh * mask / (1 - rate) * GELU'(z) in one pass. The weight gradients are
matmul.weight_gradient's (compute-dtype operands, float32 accumulation, folded over vmap).

Reverse mode only, like matmul.dense.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from dtpp_jax.model.broadcast import along_last
from dtpp_jax.model.dropout import dropout
from dtpp_jax.model.kernels.common import (accumulated_matmul, accumulation_dtype, gelu,
                                           gelu_derivative)
from dtpp_jax.model.kernels.reference import check_rate
from dtpp_jax.model.kernels.xla_cpu.matmul import weight_gradient


def _rows_sum(x):
    """Sum over every leading axis: (..., F) -> (F,) in the accumulation dtype."""
    return jnp.sum(jnp.reshape(x, (-1, x.shape[-1])), axis=0, dtype=accumulation_dtype(x.dtype))


@functools.partial(jax.custom_vjp, nondiff_argnums=(6, 7))
def feed_forward(x, w1, b1, w2, b2, words, rate: float, compute_dtype=jnp.float32):
    """dropout(GELU(x @ w1 + b1)) @ w2 + b2.

    x (..., D); w1 (D, F), b1 (F,), w2 (F, D), b2 (D,); words (2,) uint32 dropout seed
    words (dtpp_jax.model.dropout; ignored when rate == 0); rate in [0, 1); compute_dtype
    float32 or bfloat16 (matmul operands; accumulation and GELU in float32; float64 operands
    accumulate in float64). -> (..., D) float32. Gradients come back in the inputs' dtypes.
    """
    return _forward(x, w1, b1, w2, b2, words, rate, compute_dtype)[0]


def _forward(x, w1, b1, w2, b2, words, rate, compute_dtype):
    check_rate(rate)
    xc, w1c, w2c = (a.astype(compute_dtype) for a in (x, w1, w2))
    z = accumulated_matmul(xc, w1c) + along_last(b1, x.ndim)
    # dropout scales in float32 (1 / 0.9 rounds to 1.109 in bfloat16); the cast follows.
    hidden = dropout(gelu(z), words, rate).astype(compute_dtype)
    y = accumulated_matmul(hidden, w2c) + along_last(b2, x.ndim)
    # Empty arrays carry the input and parameter dtypes (residuals must be arrays).
    dtypes = tuple(jnp.zeros((0,), a.dtype) for a in (x, w1, b1, w2, b2))
    return y, (xc, z, hidden, w1c, w2c, words, dtypes)


def _feed_forward_fwd(x, w1, b1, w2, b2, words, rate, compute_dtype):
    return _forward(x, w1, b1, w2, b2, words, rate, compute_dtype)


def _feed_forward_bwd(rate, compute_dtype, residuals, g):
    xc, z, hidden, w1c, w2c, words, dtypes = residuals
    gc = g.astype(compute_dtype)
    d_hidden = dropout(accumulated_matmul(gc, w2c.T), words, rate)
    # The barrier keeps XLA from sharing erf(z) with the forward pass: shared, it is
    # materialised as one more (rows, ff) float32 tensor; recomputed, it fuses into each pass.
    dzc = (d_hidden * gelu_derivative(jax.lax.optimization_barrier(z))).astype(compute_dtype)
    grads = (accumulated_matmul(dzc, w1c.T), weight_gradient(xc, dzc, w1c), _rows_sum(dzc),
             weight_gradient(hidden, gc, w2c), _rows_sum(g))
    zero_words = np.zeros(words.shape, dtype=jax.dtypes.float0)
    return (*(grad.astype(d.dtype) for grad, d in zip(grads, dtypes)), zero_words)


feed_forward.defvjp(_feed_forward_fwd, _feed_forward_bwd)

__all__ = ["feed_forward"]

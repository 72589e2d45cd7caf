"""The Transformer FFN  y = dropout(GELU(x W1 + b1)) W2 + b2  with a hand-written reverse rule.

Why: the FFN's (rows, ff) hidden tensors are the largest activations of the training step
(38400 x 1024 per stage-2 block at batch 16), and the step is bound by memory traffic.
Autodiff of the layer-by-layer form keeps the GELU output in float32, reads it again for the
dropout, and rebuilds GELU's derivative from several saved tensors. This rule saves the
compute-dtype input, the pre-activation z (float32) and the dropped-out hidden tensor in the
compute dtype (what the second matmul reads anyway), recomputes the dropout mask from its
hash (dtpp_jax.model.dropout) and computes dz = dh * mask / (1 - rate) * GELU'(z) in one
pass. The weight gradients are dense_grad's (compute-dtype operands, float32 accumulation).

Reverse mode only, like dense_grad.dense.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from dtpp_jax.model.broadcast import along_last
from dtpp_jax.model.dense_grad import accumulated_matmul, accumulation_dtype, weight_gradient
from dtpp_jax.model.dropout import dropout

# Python floats (weakly typed): float32 stays float32, float64 gradient checks stay exact.
_INV_SQRT2 = float(1.0 / np.sqrt(2.0))
_INV_SQRT_2PI = float(1.0 / np.sqrt(2.0 * np.pi))


def _normal_cdf(x):
    return 0.5 + 0.5 * jax.lax.erf(x * _INV_SQRT2)


def gelu(x):
    """Exact (erf) GELU as PyTorch's CPU kernel computes it: x * (1 + erf(x / sqrt 2)) / 2.

    (jax.nn.gelu's erfc form is more accurate for x < -4, where GELU is below 1e-4 in
    magnitude; both are within 1.1e-6 absolute of the exact value. XLA:CPU splits the erfc
    form into three memory passes: on 38400 x 1024 float32 it took 128 ms, this 81 ms.)"""
    return x * _normal_cdf(x)


def gelu_derivative(x):
    """d GELU / dx = Phi(x) + x phi(x) (standard normal CDF and density), elementwise."""
    return _normal_cdf(x) + x * (_INV_SQRT_2PI * jnp.exp(-0.5 * x * x))


def _rows_sum(x):
    """Sum over every leading axis: (..., F) -> (F,) in the accumulation dtype."""
    return jnp.sum(jnp.reshape(x, (-1, x.shape[-1])), axis=0, dtype=accumulation_dtype(x.dtype))


@functools.partial(jax.custom_vjp, nondiff_argnums=(6, 7))
def feed_forward(x, w1, b1, w2, b2, words, rate: float, compute_dtype):
    """dropout(GELU(x @ w1 + b1)) @ w2 + b2.

    x (..., D); w1 (D, F), b1 (F,), w2 (F, D), b2 (D,); words (2,) uint32 dropout seed
    words (dtpp_jax.model.dropout; ignored when rate == 0); rate in [0, 1); compute_dtype
    float32 or bfloat16 (matmul operands; accumulation and GELU in float32; float64 operands
    accumulate in float64). -> (..., D) float32. Gradients come back in the inputs' dtypes.
    """
    return _forward(x, w1, b1, w2, b2, words, rate, compute_dtype)[0]


def _forward(x, w1, b1, w2, b2, words, rate, compute_dtype):
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"dropout rate {rate} not in [0, 1)")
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

__all__ = ["feed_forward", "gelu", "gelu_derivative"]

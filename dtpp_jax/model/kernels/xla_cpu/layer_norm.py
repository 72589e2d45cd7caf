"""LayerNorm over the last axis (float32, two-pass variance, as PyTorch) with a hand-written
reverse rule whose per-row sums are matrix-vector products.

With xhat = (x - mean) * rstd and y = xhat * s + b, the input gradient is
    dx = rstd * (g s - mean_D(g s) - xhat * mean_D(g s xhat)),
and here the two row means are the matvecs g @ s / D and (g xhat) @ s / D, while ds and db are
the column sums of g xhat and g. Autodiff's row sums reduce g * s and g * s * xhat, and
XLA:CPU hands those reductions to YNNPACK fusions that need every operand at full size, so it
writes the scale and 1/std broadcast to (rows, D) and reads them again; a matvec takes s as it
is. The forward is the reference one (it saves xhat and rstd).

Reverse mode only (jax.grad, jax.vjp, and jax.grad of a gradient), as for the set's other
custom_vjp kernels.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from dtpp_jax.model.broadcast import along_last
from dtpp_jax.model.kernels.reference import LAYER_NORM_EPS


def _rows(x):
    """(..., D) -> (rows, D)."""
    return jnp.reshape(x, (-1, x.shape[-1]))


def _forward(x, scale, bias, eps):
    x = x.astype(jnp.float32)
    mean = jnp.mean(x, axis=-1, keepdims=True)
    centred = x - mean
    var = jnp.mean(centred * centred, axis=-1, keepdims=True)
    rstd = jax.lax.rsqrt(var + eps)
    normed = centred * rstd
    return normed * along_last(scale, x.ndim) + along_last(bias, x.ndim), (normed, rstd)


def layer_norm(x, scale, bias, eps: float = LAYER_NORM_EPS):
    """LayerNorm over the last axis: x (..., D) any float dtype, scale (D,), bias (D,)
    -> (..., D) float32. Gradients come back in the inputs' dtypes."""
    return _layer_norm(x, scale, bias, float(eps))


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _layer_norm(x, scale, bias, eps):
    return _forward(x, scale, bias, eps)[0]


def _layer_norm_fwd(x, scale, bias, eps):
    y, (normed, rstd) = _forward(x, scale, bias, eps)
    # Empty arrays carry the input dtypes (residuals must be arrays).
    dtypes = tuple(jnp.zeros((0,), a.dtype) for a in (x, scale, bias))
    return y, (normed, rstd, scale, dtypes)


def _layer_norm_bwd(eps, residuals, g):
    del eps
    normed, rstd, scale, (x_dtype, scale_dtype, bias_dtype) = residuals
    width = normed.shape[-1]
    s = scale.astype(jnp.float32)
    g_rows, normed_rows = _rows(g.astype(jnp.float32)), _rows(normed)
    g_normed = g_rows * normed_rows
    mean_gs = (g_rows @ s[:, None]) * (1.0 / width)  # (rows, 1)
    mean_gs_normed = (g_normed @ s[:, None]) * (1.0 / width)
    dx = _rows(rstd) * (g_rows * s[None] - mean_gs - normed_rows * mean_gs_normed)
    return (jnp.reshape(dx, normed.shape).astype(x_dtype.dtype),
            jnp.sum(g_normed, axis=0).astype(scale_dtype.dtype),
            jnp.sum(g_rows, axis=0).astype(bias_dtype.dtype))


_layer_norm.defvjp(_layer_norm_fwd, _layer_norm_bwd)

__all__ = ["layer_norm"]

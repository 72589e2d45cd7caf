"""Arithmetic shared by every kernel set: matmul accumulation and the exact GELU."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# Python floats (weakly typed): float32 stays float32, float64 gradient checks stay exact.
_INV_SQRT2 = float(1.0 / np.sqrt(2.0))
_INV_SQRT_2PI = float(1.0 / np.sqrt(2.0 * np.pi))


def accumulation_dtype(dtype):
    """The matmul accumulation dtype for operands of `dtype`: float32, or float64 for float64
    operands (gradient checks with jax_enable_x64)."""
    return jnp.promote_types(dtype, jnp.float32)


def accumulated_matmul(a, b):
    """a @ b (jnp.matmul ranks) accumulated and returned in accumulation_dtype(a.dtype)."""
    return jnp.matmul(a, b, preferred_element_type=accumulation_dtype(a.dtype))


def cast_einsum(spec: str, a, b, compute_dtype):
    """Two-operand einsum on operands cast to `compute_dtype`, accumulated and returned in
    accumulation_dtype(compute_dtype) (float32 for float32 and bfloat16)."""
    return jnp.einsum(spec, a.astype(compute_dtype), b.astype(compute_dtype),
                      preferred_element_type=accumulation_dtype(compute_dtype))


def _normal_cdf(x):
    return 0.5 + 0.5 * jax.lax.erf(x * _INV_SQRT2)


def gelu(x):
    """Exact (erf) GELU as PyTorch's CPU kernel computes it: x * (1 + erf(x / sqrt 2)) / 2,
    elementwise, any float dtype.

    (jax.nn.gelu's erfc form is more accurate for x < -4, where GELU is below 1e-4 in
    magnitude; both are within 1.1e-6 absolute of the exact value, and XLA:CPU splits the
    erfc form into three memory passes where this one is one.)"""
    return x * _normal_cdf(x)


def gelu_derivative(x):
    """d GELU / dx = Phi(x) + x phi(x) (standard normal CDF and density), elementwise."""
    return _normal_cdf(x) + x * (_INV_SQRT_2PI * jnp.exp(-0.5 * x * x))


__all__ = ["accumulated_matmul", "accumulation_dtype", "cast_einsum", "gelu", "gelu_derivative"]

"""Savitzky-Golay smoothing and differentiation as a fixed (T, T) linear operator.

Output i is the least-squares polynomial (degree `order`) through the `window` samples
starting at clip(i - (window - 1) // 2, 0, T - window), evaluated (or differentiated
`deriv` times) at sample i. For odd windows this is the centred filter in the interior and
polynomial fitting at the edges (scipy's mode="interp"). The coefficients are computed with
numpy least squares at trace time; applying the filter is one matmul.
"""
from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np


def savgol_matrix(num_samples: int, window: int, order: int, deriv: int = 0,
                  delta: float = 1.0) -> np.ndarray:
    """(T, T) float32 operator; `window` is clipped to T, `order` to window - 1."""
    window = min(window, num_samples)
    order = min(order, window - 1)
    if deriv > order:
        return np.zeros((num_samples, num_samples), np.float32)
    offsets = np.arange(window, dtype=np.float64)
    vandermonde = offsets[:, None] ** np.arange(order + 1)[None, :]
    fit = np.linalg.pinv(vandermonde)  # (order + 1, window): samples -> polynomial coefficients
    operator = np.zeros((num_samples, num_samples), np.float64)
    for i in range(num_samples):
        start = int(np.clip(i - (window - 1) // 2, 0, num_samples - window))
        position = i - start
        # d^deriv/dx^deriv of sum_k c_k x^k at x = position.
        powers = np.array([_falling(k, deriv) * position ** max(k - deriv, 0) if k >= deriv else 0.0
                           for k in range(order + 1)])
        operator[i, start:start + window] = powers @ fit / delta ** deriv
    return operator.astype(np.float32)


def savgol_filter(signal, window: int, order: int, deriv: int = 0, delta: float = 1.0):
    """Smooth / differentiate a signal (..., T) along its last axis -> (..., T).

    `delta` is the sample spacing (s) so that derivatives come out per second.
    """
    operator = jnp.asarray(savgol_matrix(signal.shape[-1], window, order, deriv, delta))
    return signal @ operator.T


def _falling(k: int, n: int) -> float:
    """k (k-1) ... (k-n+1)."""
    return float(math.prod(range(k - n + 1, k + 1))) if n > 0 else 1.0

"""Savitzky-Golay smoothing and differentiation as scipy.signal.savgol_filter(mode="interp")
computes it, written as a fixed (T, T) linear operator.

Output i is the least-squares polynomial (degree `order`) through a window of `window`
samples, evaluated (or differentiated `deriv` times) at a position inside it:
- interior, half = window // 2 <= i < T - half: the window starts at i - (window - 1) // 2
  and the polynomial is evaluated at the window's centre, (window - 1) / 2 samples in. For
  an even window that centre lies between samples i and i + 1 (scipy's convolution
  coefficients for an even window are centred there);
- the first `half` outputs: the polynomial through samples 0 .. window - 1 at sample i;
- the last `half` outputs: the polynomial through the last `window` samples at sample i.
The coefficients are computed with numpy (float64) at trace time; applying the filter is
one matmul, so the filter is jittable and differentiable.
"""
from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np


def savgol_matrix(num_samples: int, window: int, order: int, deriv: int = 0,
                  delta: float = 1.0) -> np.ndarray:
    """(T, T) float32 operator of the filter above; `window` is clipped to T (as nuPlan
    does before calling scipy), `order` to window - 1; deriv > order gives zeros."""
    window = min(window, num_samples)
    order = min(order, window - 1)
    if deriv > order:
        return np.zeros((num_samples, num_samples), np.float32)
    offsets = np.arange(window, dtype=np.float64)
    vandermonde = offsets[:, None] ** np.arange(order + 1)[None, :]
    fit = np.linalg.pinv(vandermonde)  # (order + 1, window): samples -> polynomial coefficients
    half = window // 2
    operator = np.zeros((num_samples, num_samples), np.float64)
    for i in range(num_samples):
        if i < half:
            start, position = 0, float(i)
        elif i >= num_samples - half:
            start = num_samples - window
            position = float(i - start)
        else:
            start, position = i - (window - 1) // 2, (window - 1) / 2.0
        operator[i, start:start + window] = _derivative_row(position, order, deriv) @ fit / delta ** deriv
    return operator.astype(np.float32)


def savgol_filter(signal, window: int, order: int, deriv: int = 0, delta: float = 1.0):
    """Smooth / differentiate a signal (..., T) along its last axis -> (..., T).

    `delta` is the sample spacing (s), so that derivatives come out per second.
    """
    operator = jnp.asarray(savgol_matrix(signal.shape[-1], window, order, deriv, delta))
    return signal @ operator.T


def _derivative_row(position: float, order: int, deriv: int) -> np.ndarray:
    """(order + 1,) d^deriv/dx^deriv of x^k at x = position, for k = 0 .. order."""
    return np.array([_falling(k, deriv) * position ** (k - deriv) if k >= deriv else 0.0
                     for k in range(order + 1)])


def _falling(k: int, n: int) -> float:
    """k (k-1) ... (k-n+1)."""
    return float(math.prod(range(k - n + 1, k + 1))) if n > 0 else 1.0

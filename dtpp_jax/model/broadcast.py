"""Explicit broadcasting of a per-feature vector (rank promotion is disabled in this project)."""
from __future__ import annotations

import jax.numpy as jnp


def along_last(v, ndim: int):
    """v (D,) -> (1, ..., 1, D) of rank `ndim`, to combine with an (..., D) array."""
    return jnp.reshape(v, (1,) * (ndim - 1) + (-1,))


__all__ = ["along_last"]

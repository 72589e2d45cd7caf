"""Masked reductions over padded arrays (every floor uses them; pure, any shape)."""
from __future__ import annotations

import jax
import jax.numpy as jnp


def masked_mean(values: jax.Array, mask: jax.Array) -> jax.Array:
    """() mean of `values` (...,) where `mask` (broadcastable to values, bool) is True; 0 when
    nothing is valid. Masked entries are selected away, so NaN or inf there never leaks."""
    mask = jnp.broadcast_to(mask, values.shape)
    return jnp.sum(jnp.where(mask, values, 0.0)) / jnp.maximum(jnp.sum(mask), 1)

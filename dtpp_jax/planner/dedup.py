"""Sequential endpoint de-duplication of branch candidates."""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from jax import lax


def dedup_endpoints(endpoints: jax.Array, valid: jax.Array, radius: Any) -> jax.Array:
    """Keep a candidate unless its endpoint lies within `radius` of an earlier kept one.

    The reference's rule, in candidate order: candidate i is kept iff it is valid and
    ||endpoint_i - endpoint_j|| >= radius (strict `<` drops) for every earlier kept j.
    Invalid candidates never enter the kept set.
    Args:
      endpoints: (M, 2) f32 end positions (m).
      valid: (M,) bool candidates that exist.
      radius: () m.
    Returns: (M,) bool kept.
    """
    endpoints, valid = jnp.asarray(endpoints, jnp.float32), jnp.asarray(valid, jnp.bool_)
    if endpoints.ndim != 2 or endpoints.shape[-1] != 2 or valid.shape != endpoints.shape[:1]:
        raise ValueError(f"dedup_endpoints: endpoints {endpoints.shape} and valid "
                         f"{valid.shape}, expected (M, 2) and (M,)")
    delta = endpoints[:, None, :] - endpoints[None, :, :]
    # Direct Euclidean distance (not the |a|^2 + |b|^2 - 2ab form), as the reference.
    close = jnp.sqrt(jnp.sum(delta * delta, axis=-1)) < jnp.asarray(radius, jnp.float32)

    def visit(i, kept):
        duplicate = jnp.any(kept & close[i])
        return kept.at[i].set(valid[i] & ~duplicate)

    with jax.named_scope("dedup_endpoints"):
        return lax.fori_loop(0, endpoints.shape[0], visit, jnp.zeros(valid.shape, jnp.bool_))

"""The safe plan of a planner without a usable branch: brake to a stop along a path.

A planner that has no valid branch (no tree leaf, no usable reference path, a non-finite
plan) must still hand the tracker something drivable. Holding the current speed (constant
velocity) drives on through whatever made the planner fail; this plan brakes at a constant
`decel` to a standstill along the chosen reference path, or straight along the current
heading when no path is usable, and stays there.
Units: metres, seconds, m/s, radians; ego frame (rear axle at the origin, heading 0).
"""
from __future__ import annotations

from typing import Any

import jax.numpy as jnp

from dtpp_jax.planner.sampler import TIME_STEP


def braking_distance(v0: Any, steps: int, *, decel: float, dt: float = TIME_STEP) -> jnp.ndarray:
    """(steps,) m travelled at t = dt .. steps dt from speed v0 () m/s (clipped at >= 0)
    under a constant deceleration `decel` (m/s^2, > 0) until standstill."""
    v0 = jnp.maximum(jnp.asarray(v0, jnp.float32), 0.0)
    t = jnp.arange(1, steps + 1, dtype=jnp.float32) * dt
    moving = jnp.minimum(t, v0 / decel)  # time spent braking so far
    return v0 * moving - 0.5 * decel * moving ** 2


def stopping_plan(paths, paths_valid, v0: Any, *, steps: int, decel: float,
                  spacing: float, dt: float = TIME_STEP, path_index: Any = None) -> jnp.ndarray:
    """(steps, 3) x, y, heading braking to a stop along one reference path.

    Args:
      paths: (P, S, 4) f32 [x, y, yaw, curvature] every `spacing` m (ego frame).
      paths_valid: (P, S) bool prefix masks.
      v0: () m/s current speed. decel: m/s^2 (> 0). path_index: () int32 path to follow
        (used when it is usable), default the first usable path (paths are cheapest first).
    Returns: (steps, 3) poses at t = dt .. steps dt; along the path (interpolated, held at
      its last valid sample), or straight ahead along heading 0 without any usable path.
    """
    if decel <= 0.0:
        raise ValueError(f"stopping_plan: decel={decel} m/s^2, expected > 0")
    paths = jnp.asarray(paths, jnp.float32)
    usable = jnp.sum(paths_valid, axis=-1) >= 2  # (P,)
    first_usable = jnp.argmax(usable)
    if path_index is None:
        chosen = first_usable
    else:
        chosen = jnp.where(usable[path_index], path_index, first_usable)
    path, count = paths[chosen], jnp.sum(paths_valid[chosen])
    s = braking_distance(v0, steps, decel=decel, dt=dt)
    position = jnp.clip(s / spacing, 0.0, jnp.maximum(count - 1, 0).astype(jnp.float32))
    below = jnp.minimum(jnp.floor(position).astype(jnp.int32), jnp.maximum(count - 2, 0))
    fraction = (position - below)[:, None]
    xy = path[below, :2] + fraction * (path[below + 1, :2] - path[below, :2])
    along = jnp.concatenate([xy, path[below, 2:3]], axis=-1)
    straight = jnp.stack([s, jnp.zeros_like(s), jnp.zeros_like(s)], axis=-1)
    return jnp.where(jnp.any(usable), along, straight)

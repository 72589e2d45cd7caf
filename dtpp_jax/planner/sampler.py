"""Cubic velocity profiles sampled along a reference path: the tree's edge generator.

A branch segment follows one reference path with a speed profile
v(t) = c0 + c1 t + c2 t^2 + c3 t^3 fixed by v(0) = v0, v'(0) = a0, v(tf) = vf, v'(tf) = 0.
Its arc length is a left Riemann sum of v and its pose is read from the path sample at
trunc(s / spacing), without interpolation (REFERENCE.md section 3.2). Everything is float32
and written in the reference's order of operations, so the golden sampler is reproduced
within one path sample.

Paths are (S, 4) float32 rows [x, y, yaw, curvature] at `cfg.path_spacing` m with a valid
prefix mask (S,). Trajectory rows are [x, y, yaw, v, a, curvature] (TRAJ_COLUMNS).
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from jax import lax

from dtpp_jax.config import PlannerConfig

TIME_STEP = 0.1  # s; the whole project runs at 10 Hz (SceneConfig.dt)
NUM_PATH_COLUMNS = 4
NUM_TRAJ_COLUMNS = 6


def num_steps_for(duration: float) -> int:
    """Number of 0.1 s steps in `duration` seconds (static Python int)."""
    steps = int(round(duration / TIME_STEP))
    if steps <= 0:
        raise ValueError(f"horizon {duration!r} s gives {steps} steps; expected > 0")
    return steps


def exact_divide(numerator: Any, denominator: Any) -> jax.Array:
    """IEEE float32 division numerator / denominator, broadcast to the numerator's shape.

    XLA rewrites `x / broadcast(c)` as `x * (1 / c)`, which is one ulp off and moves path
    indices by a sample. A divisor that depends on the numerator is not a broadcast, and the
    optimisation barrier keeps the simplifier from seeing through it. Numerators must be
    finite (an Inf numerator gives NaN).
    Args: numerator (...,) f32; denominator () or broadcastable f32. Returns (...,) f32.
    """
    numerator = jnp.asarray(numerator, jnp.float32)
    full = lax.optimization_barrier(numerator * 0.0 + jnp.asarray(denominator, jnp.float32))
    return numerator / full


def cubic_speed_profile(v0: Any, a0: Any, vf: Any, tf: float,
                        num_steps: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Closed-form cubic speed profile on N + 1 time samples.

    Args:
      v0, a0: () initial speed (m/s) and acceleration (m/s^2).
      vf: () target speed at `tf` (m/s); the final acceleration is 0.
      tf: profile duration (s), Python float or () array.
      num_steps: N, static int.
    Returns:
      t (N+1,) s with t_k = float32(k tf) / float32(N); v (N+1,) m/s; a (N+1,) m/s^2,
      all float32. v and a are 4-term matrix products [1, t, t^2, t^3] @ c (as the reference).
    """
    f32 = jnp.float32
    v0, a0, vf = (jnp.asarray(x, f32) for x in (v0, a0, vf))
    tf = jnp.asarray(tf, f32)
    tf2, tf3 = tf * tf, tf * tf * tf
    t = exact_divide(jnp.arange(num_steps + 1, dtype=f32) * tf, f32(num_steps))
    c2 = (exact_divide(-2.0 * a0, tf) - exact_divide(3.0 * v0, tf2)
          + exact_divide(3.0 * vf, tf2))
    c3 = exact_divide(a0, tf2) + exact_divide(2.0 * v0, tf3) - exact_divide(2.0 * vf, tf3)
    coeffs = jnp.stack([v0, a0, c2, c3])
    ones, zeros = jnp.ones_like(t), jnp.zeros_like(t)
    speed_basis = jnp.stack([ones, t, t * t, t * t * t], axis=-1)
    accel_basis = jnp.stack([zeros, ones, 2.0 * t, 3.0 * (t * t)], axis=-1)
    # HIGHEST: a TF32 matmul on an accelerator would move path indices by many samples.
    v = jnp.dot(speed_basis, coeffs, precision=lax.Precision.HIGHEST)
    a = jnp.dot(accel_basis, coeffs, precision=lax.Precision.HIGHEST)
    return t, v, a


def arc_length(v: jax.Array, s_offset: Any, tf: float) -> jax.Array:
    """Left Riemann arc length s_k = s_offset + sum_{j<k} (v_j tf) / N.

    Args: v (N+1,) m/s; s_offset () m; tf duration (s).
    Returns: s (N+1,) m, float32 (each term is a multiply then a divide, as the reference).
    """
    f32 = jnp.float32
    num_steps = v.shape[-1] - 1
    terms = exact_divide(v[:-1] * jnp.asarray(tf, f32), f32(num_steps))
    travelled = jnp.concatenate([jnp.zeros((1,), f32), jnp.cumsum(terms)])
    return travelled + jnp.asarray(s_offset, f32)


def arc_length_to_index(s: jax.Array, *, spacing: float) -> jax.Array:
    """Path sample index trunc(s / float32(spacing)), toward zero (may be negative).

    Args: s (...,) m float32. Returns: (...,) int32.
    """
    return exact_divide(s, jnp.float32(spacing)).astype(jnp.int32)


def resolve_index(index: jax.Array, num_valid: jax.Array, *, wrap_negative: bool) -> jax.Array:
    """Map raw path indices onto the valid prefix [0, num_valid - 1].

    Negative indices clamp to 0, or wrap to num_valid + index when `wrap_negative` (the
    reference's negative indexing quirk). Indices past the end clamp to the last valid
    sample (the drop rule in `profile_along_path` decides validity).
    Args: index (...,) int32; num_valid () int32. Returns: (...,) int32.
    """
    if wrap_negative:
        index = jnp.where(index < 0, index + num_valid, index)
    return jnp.clip(index, 0, jnp.maximum(num_valid - 1, 0))


def gather_path(path: jax.Array, path_valid: jax.Array, index: jax.Array, *,
                wrap_negative: bool = False) -> jax.Array:
    """Rows of `path` at raw indices (no interpolation).

    Args: path (S, 4) f32; path_valid (S,) bool prefix; index (...,) int32 raw indices.
    Returns: (..., 4) f32 path rows [x, y, yaw, curvature].
    """
    path, path_valid = jnp.asarray(path), jnp.asarray(path_valid)
    num_valid = jnp.sum(path_valid.astype(jnp.int32))
    return path[resolve_index(jnp.asarray(index), num_valid, wrap_negative=wrap_negative)]


@struct.dataclass
class PathProfile:
    """One speed profile along one path, including the t = 0 sample (N + 1 rows).

    Fields:
      t, v, a, s: (N+1,) f32 time (s), speed (m/s), acceleration (m/s^2), arc length (m).
      raw_index: (N+1,) int32 trunc(s / spacing), before wrapping or clamping.
      index: (N+1,) int32 path sample actually read (wrapped or clamped into the valid prefix).
      rows: (N+1, 6) f32 [x, y, yaw, v, a, curvature].
      returned: () bool, the path is valid and the last raw index lies on its valid prefix.
    """

    t: Any
    v: Any
    a: Any
    s: Any
    raw_index: Any
    index: Any
    rows: Any
    returned: Any


def profile_along_path(path: jax.Array, path_valid: jax.Array, v0: Any, a0: Any, vf: Any,
                       s_offset: Any, *, tf: float, num_steps: int,
                       cfg: PlannerConfig) -> PathProfile:
    """Sample a cubic speed profile along one path (see `PathProfile`).

    Args:
      path: (S, 4) f32 [x, y, yaw, curvature] at cfg.path_spacing m.
      path_valid: (S,) bool, a prefix.
      v0, a0, vf: () m/s, m/s^2, m/s; s_offset: () m arc length where the profile starts.
      tf: duration (s); num_steps: N, static.
    Drop rule (reference): only the last index is checked against the valid end.
    """
    path, path_valid = jnp.asarray(path, jnp.float32), jnp.asarray(path_valid)
    _check_path(path, path_valid)
    t, v, a = cubic_speed_profile(v0, a0, vf, tf, num_steps)
    s = arc_length(v, s_offset, tf)
    raw_index = arc_length_to_index(s, spacing=cfg.path_spacing)
    num_valid = jnp.sum(path_valid.astype(jnp.int32))
    index = resolve_index(raw_index, num_valid, wrap_negative=cfg.wrap_negative_index)
    picked = path[index]
    rows = jnp.concatenate([picked[:, :3], v[:, None], a[:, None], picked[:, 3:4]], axis=-1)
    returned = (num_valid > 0) & (raw_index[-1] <= num_valid - 1)
    return PathProfile(t=t, v=v, a=a, s=s, raw_index=raw_index, index=index, rows=rows,
                       returned=returned)


def within_dynamic_limits(traj: jax.Array, *, cfg: PlannerConfig) -> jax.Array:
    """Feasibility of trajectory rows (off in the reference; used when cfg.dynamic_limits).

    Args: traj (..., T, 6) [x, y, yaw, v, a, curvature].
    Returns: (...,) bool: v in cfg.speed_range, a in cfg.accel_range, |kappa| v^2 <=
      cfg.max_lateral_accel and |kappa| <= cfg.max_curvature at every step.
    """
    v, a, kappa = traj[..., 3], traj[..., 4], traj[..., 5]
    ok = ((v >= cfg.speed_range[0]) & (v <= cfg.speed_range[1])
          & (a >= cfg.accel_range[0]) & (a <= cfg.accel_range[1])
          & (jnp.abs(kappa) * v * v <= cfg.max_lateral_accel)
          & (jnp.abs(kappa) <= cfg.max_curvature))
    return jnp.all(ok, axis=-1)


def sample_along_path(path: jax.Array, path_valid: jax.Array, v0: Any, a0: Any, vf: Any,
                      s_offset: Any, *, tf: float, num_steps: int,
                      cfg: PlannerConfig) -> tuple[jax.Array, jax.Array]:
    """One branch segment: the profile without its t = 0 row.

    Args: as `profile_along_path`.
    Returns:
      traj: (N, 6) f32 [x, y, yaw, v, a, curvature] at t = tf/N .. tf.
      valid: () bool, False when the last index runs past the valid end of the path (or the
        path is empty), and when cfg.dynamic_limits and a limit fails.
    """
    profile = profile_along_path(path, path_valid, v0, a0, vf, s_offset, tf=tf,
                                 num_steps=num_steps, cfg=cfg)
    traj = profile.rows[1:]
    valid = profile.returned
    if cfg.dynamic_limits:
        valid = valid & within_dynamic_limits(traj, cfg=cfg)
    return traj, valid


def target_speeds(v0: Any, speed_limit: Any, window: tuple[float, float],
                  num: int) -> jax.Array:
    """Target speeds linspace(max(v0 + window[0], 0), min(v0 + window[1], limit), num).

    Evaluated like torch.linspace in float32 (start + i*step for the first half, end -
    (num-1-i)*step for the second) so the grid matches the reference bit for bit.
    Args: v0 () m/s; speed_limit () m/s; window (low, high) m/s offsets; num static.
    Returns: (num,) f32 m/s.
    """
    f32 = jnp.float32
    v0 = jnp.asarray(v0, f32)
    start = jnp.maximum(v0 + f32(window[0]), f32(0.0))
    end = jnp.minimum(v0 + f32(window[1]), jnp.asarray(speed_limit, f32))
    if num == 1:
        return start[None]
    step = exact_divide(end - start, f32(num - 1))
    i = jnp.arange(num, dtype=f32)
    from_start = start + step * i
    from_end = end - step * (f32(num - 1) - i)
    return jnp.where(jnp.arange(num) < num // 2, from_start, from_end)


def _check_path(path: jax.Array, path_valid: jax.Array) -> None:
    """Static shape / dtype check (runs at trace time)."""
    if path.ndim != 2 or path.shape[-1] != NUM_PATH_COLUMNS:
        raise ValueError(f"path has shape {path.shape}, expected (S, {NUM_PATH_COLUMNS}) "
                         "[x, y, yaw, curvature]")
    if path_valid.shape != path.shape[:1] or path_valid.dtype != jnp.bool_:
        raise ValueError(f"path_valid has shape {path_valid.shape} dtype {path_valid.dtype}, "
                         f"expected ({path.shape[0]},) bool")

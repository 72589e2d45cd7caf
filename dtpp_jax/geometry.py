"""Planar basics shared by every floor: angle wrapping, frame changes, "far" stand-ins.

Units: metres and radians; headings counter-clockwise from +x. A pose is [x, y, yaw]; the
frame of a pose has its origin at (x, y) and its x axis along yaw. Every function takes
numpy arrays (host side, the dtype is kept) or JAX arrays (traced; pure, no jax.jit) and
returns the same kind; any leading shape broadcasts.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# Stand-ins for "nothing valid in reach": finite so that min / argmin stay well defined and
# no inf arithmetic happens; each larger than any real value of its kind.
FAR_DISTANCE_M = 1e6  # a distance (m)
FAR_SQUARED_DISTANCE_M2 = 1e9  # a squared distance (m^2)


def _xp(*arrays):
    """jax.numpy when any input is a JAX array (or tracer), else numpy."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def wrap_angle(angle):
    """Radians (...,) -> the same angles in (-pi, pi] (piecewise identity: gradient 1)."""
    xp = _xp(angle)
    wrapped = xp.pi - xp.mod(xp.pi - xp.asarray(angle), 2.0 * xp.pi)
    # Rounding inside mod can land on -pi for an angle just above pi: report it as pi.
    return xp.where(wrapped <= -xp.pi, -wrapped, wrapped)


def wrap_angle_atan2(angle: jax.Array) -> jax.Array:
    """Radians (...,) -> atan2(sin, cos) in [-pi, pi] (JAX; gradient 1 through sin and cos).

    Differs from wrap_angle in the last bits and at exactly +-pi; kept where golden values
    pin the results (the cost's interaction features, the training loss's heading error).
    Elsewhere use wrap_angle.
    """
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def rotate(vectors, angle):
    """Vectors (..., 2) rotated counter-clockwise by `angle` (...,) rad -> (..., 2)."""
    xp = _xp(vectors, angle)
    c, s = xp.cos(angle), xp.sin(angle)
    return xp.stack([c * vectors[..., 0] - s * vectors[..., 1],
                     s * vectors[..., 0] + c * vectors[..., 1]], axis=-1)


def vectors_to_frame(vectors, yaw):
    """World vectors (..., 2) -> their components in a frame of heading `yaw` () rad."""
    xp = _xp(vectors, yaw)
    c, s = xp.cos(yaw), xp.sin(yaw)
    return xp.stack([c * vectors[..., 0] + s * vectors[..., 1],
                     -s * vectors[..., 0] + c * vectors[..., 1]], axis=-1)


def points_to_frame(xy, pose):
    """World points (..., 2) m -> the frame of pose (3,) [x, y, yaw] (m)."""
    xp = _xp(xy, pose)
    c, s = xp.cos(pose[2]), xp.sin(pose[2])
    dx, dy = xy[..., 0] - pose[0], xy[..., 1] - pose[1]
    return xp.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def poses_to_frame(poses, pose):
    """World poses (..., 3) [x, y, yaw] -> poses in the frame of pose (3,), yaw wrapped."""
    xp = _xp(poses, pose)
    xy = points_to_frame(poses[..., :2], pose)
    return xp.stack([xy[..., 0], xy[..., 1], wrap_angle(poses[..., 2] - pose[2])], axis=-1)


def poses_from_frame(poses, pose):
    """Poses (..., 3) in the frame of pose (3,) [x, y, yaw] -> world poses, yaw wrapped."""
    xp = _xp(poses, pose)
    c, s = xp.cos(pose[2]), xp.sin(pose[2])
    x, y = poses[..., 0], poses[..., 1]
    return xp.stack([pose[0] + c * x - s * y, pose[1] + s * x + c * y,
                     wrap_angle(poses[..., 2] + pose[2])], axis=-1)

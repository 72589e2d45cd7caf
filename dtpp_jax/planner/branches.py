"""Tree branches: stage-1 nodes from the root and the stage-2 candidate pool of each node.

Candidates are ordered paths outer, target speeds inner (as the reference), which fixes the
outcome of the sequential endpoint de-duplication. Invalid candidates keep their slot with
an all-zero trajectory and valid = False, so every shape is fixed.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dtpp_jax.config import PlannerConfig
from dtpp_jax.planner.dedup import dedup_endpoints
from dtpp_jax.planner.sampler import (
    NUM_PATH_COLUMNS, NUM_TRAJ_COLUMNS, num_steps_for, profile_along_path, target_speeds,
    within_dynamic_limits)

NO_PARENT = -1


@struct.dataclass
class Branches:
    """Fixed-size set of branches (leading dims `...` = (M,) or (K, C) for a pool).

    Fields:
      traj: (..., T, 6) f32 [x, y, yaw, v, a, curvature], ego frame, t = 0.1 .. T/10 s;
        all zeros where not valid.
      valid: (...,) bool.
      path_index: (...,) int32 reference path followed by the branch's last segment.
      end_index: (...,) int32 path sample index of the end point.
      target_speed: (...,) f32 m/s, the segment's target speed vf.
      parent: (...,) int32 kept-node index of a stage-2 branch; NO_PARENT for stage 1.
    """

    traj: Any
    valid: Any
    path_index: Any
    end_index: Any
    target_speed: Any
    parent: Any


def first_stage_branches(paths: jax.Array, paths_valid: jax.Array, v0: Any, a0: Any,
                         speed_limit: Any, *, cfg: PlannerConfig) -> Branches:
    """Stage-1 nodes: every path x cfg.first_stage_speeds target speeds from the root.

    Args:
      paths: (P, S, 4) f32 [x, y, yaw, curvature] at cfg.path_spacing m.
      paths_valid: (P, S) bool prefix masks.
      v0, a0: () ego speed (m/s) and acceleration (m/s^2) at t = 0.
      speed_limit: () m/s.
    Returns: Branches with M1 = P * N1 rows, traj (M1, 30, 6); index m = p * N1 + j.
      Valid = the path holds the profile's end and no earlier kept node ends within
      cfg.dedup_distance (and the dynamic limits hold, if enabled).
    """
    paths, paths_valid = jnp.asarray(paths, jnp.float32), jnp.asarray(paths_valid)
    _check_paths(paths, paths_valid)
    num_paths = paths.shape[0]
    num_speeds = cfg.first_stage_speeds
    speeds = target_speeds(v0, speed_limit, cfg.first_stage_speed_window, num_speeds)
    with jax.named_scope("first_stage_branches"):
        traj, returned, end_index = _segments_on_paths(
            paths, paths_valid, v0, a0, speeds, jnp.zeros((num_paths,), jnp.float32),
            tf=cfg.first_stage_horizon, cfg=cfg)
        kept = dedup_endpoints(traj[:, -1, :2], returned, cfg.dedup_distance)
    path_index = jnp.repeat(jnp.arange(num_paths, dtype=jnp.int32), num_speeds)
    return Branches(
        traj=jnp.where(kept[:, None, None], traj, 0.0), valid=kept, path_index=path_index,
        end_index=end_index, target_speed=jnp.tile(speeds, num_paths),
        parent=jnp.full(kept.shape, NO_PARENT, jnp.int32))


def nearest_path_points(paths: jax.Array, paths_valid: jax.Array,
                        point: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Nearest valid sample of every path to `point`.

    Args: paths (P, S, 4) f32; paths_valid (P, S) bool; point (2,) f32 (x, y) m.
    Returns: index (P,) int32 (first of ties; 0 for an empty path), distance (P,) f32 m
      (+inf for an empty path).
    """
    paths, paths_valid = jnp.asarray(paths), jnp.asarray(paths_valid)
    delta = paths[..., :2] - jnp.asarray(point)[None, None, :]
    distance = jnp.sqrt(jnp.sum(delta * delta, axis=-1))
    distance = jnp.where(paths_valid, distance, jnp.inf)
    index = jnp.argmin(distance, axis=-1).astype(jnp.int32)
    return index, jnp.min(distance, axis=-1)


def second_stage_candidates(paths: jax.Array, paths_valid: jax.Array, parents: jax.Array,
                            parents_valid: jax.Array, speed_limit: Any, *,
                            cfg: PlannerConfig) -> Branches:
    """Stage-2 candidate pool: children of every kept node on every path passing its end.

    A path passes a node if one of its valid samples lies within cfg.path_pass_distance
    (strict) of the node's end (x, y); the child starts at that path's nearest sample,
    offset = float32(index) * float32(spacing), with v0 / a0 = the node's end speed /
    acceleration and targets linspace(max(v0 - 5, 0), min(v0 + 5, limit), N2). Children
    are de-duplicated per parent (paths outer, speeds inner).
    Args:
      paths: (P, S, 4) f32; paths_valid: (P, S) bool.
      parents: (K, T1, 6) f32 kept stage-1 nodes; parents_valid: (K,) bool.
      speed_limit: () m/s.
    Returns: Branches with leading dims (K, C = P * N2); traj (K, C, T1 + T2, 6) is the
      parent's T1 steps followed by the child's T2 = 50 steps; parent = k.
    """
    paths, paths_valid = jnp.asarray(paths, jnp.float32), jnp.asarray(paths_valid)
    parents, parents_valid = jnp.asarray(parents, jnp.float32), jnp.asarray(parents_valid)
    _check_paths(paths, paths_valid)
    if parents.ndim != 3 or parents.shape[-1] != NUM_TRAJ_COLUMNS or \
            parents_valid.shape != parents.shape[:1]:
        raise ValueError(f"parents {parents.shape} / parents_valid {parents_valid.shape}, "
                         f"expected (K, T, {NUM_TRAJ_COLUMNS}) and (K,)")

    def children_of(parent, parent_valid):
        end = parent[-1]
        start_index, distance = nearest_path_points(paths, paths_valid, end[:2])
        passes = distance < jnp.float32(cfg.path_pass_distance)
        offsets = start_index.astype(jnp.float32) * jnp.float32(cfg.path_spacing)
        speeds = target_speeds(end[3], speed_limit, cfg.second_stage_speed_window,
                               cfg.second_stage_speeds)
        traj, returned, end_index = _segments_on_paths(
            paths, paths_valid, end[3], end[4], speeds, offsets,
            tf=cfg.horizon - cfg.first_stage_horizon, cfg=cfg)
        candidate = returned & parent_valid & jnp.repeat(passes, speeds.shape[0])
        kept = dedup_endpoints(traj[:, -1, :2], candidate, cfg.dedup_distance)
        full = jnp.concatenate(
            [jnp.broadcast_to(parent[None], (traj.shape[0],) + parent.shape), traj], axis=1)
        return jnp.where(kept[:, None, None], full, 0.0), kept, end_index, speeds

    with jax.named_scope("second_stage_candidates"):
        traj, valid, end_index, speeds = jax.vmap(children_of)(parents, parents_valid)
    num_parents, num_children = valid.shape
    num_speeds = cfg.second_stage_speeds
    path_index = jnp.repeat(jnp.arange(paths.shape[0], dtype=jnp.int32), num_speeds)
    return Branches(
        traj=traj, valid=valid, end_index=end_index,
        path_index=jnp.broadcast_to(path_index[None], valid.shape),
        target_speed=jnp.tile(speeds, (1, paths.shape[0])),
        parent=jnp.broadcast_to(jnp.arange(num_parents, dtype=jnp.int32)[:, None],
                                (num_parents, num_children)))


def _segments_on_paths(paths: jax.Array, paths_valid: jax.Array, v0: Any, a0: Any,
                       speeds: jax.Array, offsets: jax.Array, *, tf: float,
                       cfg: PlannerConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Profiles for every (path, target speed), flattened path-major.

    Args: paths (P, S, 4); paths_valid (P, S); v0, a0 (); speeds (N,) m/s; offsets (P,) m.
    Returns: traj (P*N, T, 6) without the t = 0 row, returned (P*N,) bool (with the dynamic
      limits applied when enabled), end_index (P*N,) int32.
    """
    num_steps = num_steps_for(tf)

    def one(path, path_valid, vf, offset):
        return profile_along_path(path, path_valid, v0, a0, vf, offset, tf=tf,
                                  num_steps=num_steps, cfg=cfg)

    per_speed = jax.vmap(one, in_axes=(None, None, 0, None))
    profile = jax.vmap(per_speed, in_axes=(0, 0, None, 0))(paths, paths_valid, speeds, offsets)
    count = paths.shape[0] * speeds.shape[0]
    traj = profile.rows[:, :, 1:].reshape(count, num_steps, NUM_TRAJ_COLUMNS)
    returned = profile.returned.reshape(count)
    if cfg.dynamic_limits:
        returned = returned & within_dynamic_limits(traj, cfg=cfg)
    return traj, returned, profile.index[:, :, -1].reshape(count)


def _check_paths(paths: jax.Array, paths_valid: jax.Array) -> None:
    """Static shape / dtype check of the (P, S, 4) paths and their (P, S) bool mask."""
    if paths.ndim != 3 or paths.shape[-1] != NUM_PATH_COLUMNS:
        raise ValueError(f"paths has shape {paths.shape}, expected (P, S, {NUM_PATH_COLUMNS})"
                         " [x, y, yaw, curvature]")
    if paths_valid.shape != paths.shape[:2] or paths_valid.dtype != jnp.bool_:
        raise ValueError(f"paths_valid has shape {paths_valid.shape} dtype "
                         f"{paths_valid.dtype}, expected {paths.shape[:2]} bool")

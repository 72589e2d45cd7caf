"""Reactive agents: the Intelligent Driver Model along fixed lane-centreline paths.

Each agent follows one polyline chosen at t = 0 (the caller picks the successor chain) and
keeps only its arc length `s` and speed `v`. Its leader is the nearest of: any obstacle box
(ego, other agents, replayed objects) that overlaps the agent's swept strip (path x agent
width) ahead of it, and the entry of a red stop region on its path. IDM:
s* = s0 + max(0, vT + v (v - v_lead) / (2 sqrt(a b))),
acc = a [1 - (v / v0)^delta - (s* / max(gap - L/2, s0))^2], clipped to `accel_range`,
with `gap` the along-path distance from the agent's centre to the leader's near edge.
Agents farther than `removal_distance` from the ego are deactivated for good.
Past the end of its path an agent continues straight along the last segment.

Leader search cost: the exact box test runs only on the LEADER_CANDIDATES obstacles that
first meet a path cross-section nearest along the path by a cheaper necessary test (the two
boxes' projections overlap on the section's own two axes: half the separating-axis test, on
the whole (O, S) grid). A box overlap implies that contact at the same sample, so the search
is exact whenever at most LEADER_CANDIDATES obstacles touch the strip ahead (the candidates
keep their original order, so ties resolve alike); beyond that the leader is missed only if
that many near misses (boxes rotated against the path, by its corners) all come first.
Measured on the logged states of the 23 shared scenes: identical leaders in 3734 of 3734
agent-steps, and the search 4x faster (8 scenes x 32 agents x 49 obstacles x 100 samples).
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dtpp_jax.sim import geometry
from dtpp_jax.config_sim import IDMConfig

LEADER_CANDIDATES = 8  # obstacles per agent given the exact box test (module docstring)


@struct.dataclass
class AgentPaths:
    """Fixed per-agent data, chosen at t = 0. N agents, S path samples.

    Fields:
      points: (N, S, 3) f32 path x, y (m), heading (rad), ~uniform spacing (0.1-0.5 m).
      valid: (N, S) bool, a prefix of each row (at least 2 samples for a usable path).
      length, width: (N,) f32 m, the agent's box.
      speed_limit: (N,) f32 m/s; <= 0 means unknown (the default limit applies).
    """

    points: Any
    valid: Any
    length: Any
    width: Any
    speed_limit: Any


@struct.dataclass
class IDMAgents:
    """Dynamic IDM state: s (N,) m along the own path, v (N,) m/s >= 0, active (N,) bool."""

    s: Any
    v: Any
    active: Any


def path_pose(points, valid, s):
    """Pose (3,) [x, y, heading] at arc length s (m) on a path (S, 3) with mask (S,).

    Arc length is measured along the polyline (samples at any spacing) and the heading is
    the segment's chord direction; baselines.path_pose instead reads uniformly spaced
    samples and interpolates their stored yaw."""
    arclength = geometry.polyline_arclength(points[:, :2], valid)
    last = jnp.maximum(jnp.sum(valid) - 1, 1)
    segment = jnp.clip(jnp.searchsorted(arclength, s, side="right") - 1, 0, last - 1)
    start, end = points[segment, :2], points[segment + 1, :2]
    seg_length = jnp.maximum(arclength[segment + 1] - arclength[segment], 1e-9)
    # Linear inside the path, straight extrapolation before the start / after the end.
    fraction = (s - arclength[segment]) / seg_length
    xy = start + fraction * (end - start)
    heading = jnp.arctan2(end[1] - start[1], end[0] - start[0])
    return jnp.concatenate([xy, heading[None]])


def agent_boxes(agents: IDMAgents, paths: AgentPaths):
    """Current agent boxes with velocities (N, 7): [x, y, yaw, vx, vy, length, width]."""
    pose = jax.vmap(path_pose)(paths.points, paths.valid, agents.s)
    velocity = agents.v[:, None] * geometry.heading_vector(pose[:, 2])
    return jnp.concatenate([pose, velocity, paths.length[:, None], paths.width[:, None]], axis=-1)


def agents_from_boxes(boxes, valid, paths: AgentPaths) -> IDMAgents:
    """Initial state from observed boxes (N, 7) [x, y, yaw, vx, vy, length, width], valid (N,).

    s is the projection of each box centre on its own path, v the speed magnitude.
    """
    project = jax.vmap(lambda p, pts, ok: geometry.project_to_polyline(p, pts[:, :2], ok)["s"])
    usable = valid & (jnp.sum(paths.valid, axis=-1) >= 2)
    return IDMAgents(s=project(boxes[:, :2], paths.points, paths.valid),
                     v=jnp.hypot(boxes[:, 3], boxes[:, 4]), active=usable)


def idm_acceleration(v, target_speed, gap, leader_speed, length, *, cfg: IDMConfig = IDMConfig()):
    """IDM acceleration (m/s^2), any equal shapes: speeds m/s, gap (centre to leader) and length m."""
    interaction = v * cfg.headway + v * (v - leader_speed) / (
        2.0 * jnp.sqrt(cfg.max_accel * cfg.comfort_decel))
    desired_gap = cfg.min_gap + jnp.maximum(interaction, 0.0)
    bumper_gap = jnp.maximum(gap - 0.5 * length, cfg.min_gap)
    accel = cfg.max_accel * (1.0 - (v / target_speed) ** cfg.exponent
                             - (desired_gap / bumper_gap) ** 2)
    return jnp.clip(accel, cfg.accel_range[0], cfg.accel_range[1])


def leader_on_path(points, valid, s, width, obstacles, obstacles_valid, stop_region, *,
                   cfg: IDMConfig = IDMConfig(), candidates: int = LEADER_CANDIDATES):
    """Nearest leader ahead of one agent.

    Args:
      points (S, 3), valid (S,): the agent's path. s: () m, width: () m (the agent's).
      obstacles: (O, 7) [x, y, yaw, vx, vy, length, width] boxes; obstacles_valid: (O,) bool.
      stop_region: (S,) bool, path samples governed by a red light (the stop line is the first
        sample of each red run).
      candidates: obstacles given the exact box test (module docstring); >= O tests all.
    Returns (gap, leader_speed): () m from the agent's centre to the leader's near edge (rounded
      down by half a sample, `no_leader_gap` without a leader) and () m/s along the path.
    """
    arclength = geometry.polyline_arclength(points[:, :2], valid)
    sample_length = jnp.maximum(jnp.diff(arclength, prepend=arclength[:1]), 1e-3)
    sample_length = sample_length.at[0].set(jnp.maximum(arclength[1] - arclength[0], 1e-3))
    ahead = valid & (arclength > s)
    # Cross-sections of the swept strip: thin boxes along the path, as wide as the agent;
    # one (O, S) grid of separating-axis tests with the heading vectors computed once.
    section_half = jnp.stack([0.5 * sample_length, jnp.broadcast_to(0.5 * width, sample_length.shape)], -1)
    if candidates < obstacles.shape[0]:
        obstacles, obstacles_valid = _leader_candidates(
            points, arclength, ahead, section_half, obstacles, obstacles_valid, candidates)
    hits = geometry.oriented_overlap(
        points[None, :, :2], geometry.heading_vector(points[None, :, 2]), section_half[None],
        obstacles[:, None, :2], geometry.heading_vector(obstacles[:, None, 2]), 0.5 * obstacles[:, None, 5:7])
    blocked = hits & ahead[None, :] & obstacles_valid[:, None]
    edge = arclength - 0.5 * sample_length
    first = jnp.argmax(blocked, axis=-1)  # first blocked sample per obstacle
    distance = jnp.where(jnp.any(blocked, axis=-1), edge[first] - s, cfg.no_leader_gap)
    along = jnp.sum(obstacles[:, 3:5] * geometry.heading_vector(points[first, 2]), axis=-1)
    red_entry = stop_region & ~jnp.concatenate([jnp.zeros((1,), bool), stop_region[:-1]]) & ahead
    stop_distance = jnp.min(jnp.where(red_entry, arclength - s, cfg.no_leader_gap))
    nearest = jnp.argmin(distance)
    use_stop = stop_distance < distance[nearest]
    gap = jnp.maximum(jnp.where(use_stop, stop_distance, distance[nearest]), 0.0)
    return gap, jnp.where(use_stop, 0.0, along[nearest])


def _leader_candidates(points, arclength, ahead, section_half, obstacles, obstacles_valid,
                       count: int):
    """The `count` obstacles (count, 7) that first meet a path cross-section nearest along
    the path by a necessary test (their projections overlap on both axes of the section), and
    their validity (count,) (False: no such contact ahead)."""
    forward = geometry.heading_vector(points[:, 2])  # (S, 2)
    heading = geometry.heading_vector(obstacles[:, 2])  # (O, 2)
    rel_x = obstacles[:, None, 0] - points[None, :, 0]  # (O, S)
    rel_y = obstacles[:, None, 1] - points[None, :, 1]
    along = rel_x * forward[None, :, 0] + rel_y * forward[None, :, 1]
    across = rel_y * forward[None, :, 0] - rel_x * forward[None, :, 1]
    cos = jnp.abs(heading[:, None, 0] * forward[None, :, 0] + heading[:, None, 1] * forward[None, :, 1])
    sin = jnp.abs(heading[:, None, 1] * forward[None, :, 0] - heading[:, None, 0] * forward[None, :, 1])
    half_length, half_width = 0.5 * obstacles[:, None, 5], 0.5 * obstacles[:, None, 6]
    near = ((jnp.abs(along) <= section_half[None, :, 0] + half_length * cos + half_width * sin)
            & (jnp.abs(across) <= section_half[None, :, 1] + half_length * sin + half_width * cos)
            & ahead[None, :] & obstacles_valid[:, None])  # (O, S)
    touched = jnp.any(near, axis=-1)
    first = jnp.where(touched, arclength[jnp.argmax(near, axis=-1)], jnp.inf)
    _, chosen = jax.lax.top_k(-first, count)
    chosen = jnp.sort(chosen)  # original order: ties in gap resolve as the full search does
    return obstacles[chosen], touched[chosen]


def idm_step(agents: IDMAgents, paths: AgentPaths, ego_box, *, stop_region=None,
             obstacles=None, obstacles_valid=None, dt: float = 0.1,
             cfg: IDMConfig = IDMConfig()) -> IDMAgents:
    """Advance all agents one step of dt s.

    Args:
      agents: state, fields (N,). paths: AgentPaths, fields (N, S, 3) / (N, S) / (N,).
      ego_box: (7,) ego [x_centre, y_centre, yaw, vx, vy, length, width] (m, rad, m/s).
      stop_region: optional (N, S) bool, red-light samples of each path at this step.
      obstacles, obstacles_valid: optional (O, 7) / (O,) other boxes (log-replayed objects).
    Returns the new IDMAgents (inactive agents keep their state).
    """
    num_agents, num_samples = paths.valid.shape
    boxes = agent_boxes(agents, paths)
    near = jnp.hypot(boxes[:, 0] - ego_box[0], boxes[:, 1] - ego_box[1]) <= cfg.removal_distance
    active = agents.active & near
    extra = jnp.zeros((0, 7), boxes.dtype) if obstacles is None else obstacles
    extra_valid = jnp.zeros((extra.shape[0],), bool) if obstacles_valid is None else obstacles_valid
    all_boxes = jnp.concatenate([ego_box[None, :].astype(boxes.dtype), extra, boxes], axis=0)
    others = jnp.concatenate([jnp.ones((1,), bool), extra_valid, active])
    not_self = jnp.concatenate([jnp.ones((num_agents, 1 + extra.shape[0]), bool),
                                ~jnp.eye(num_agents, dtype=bool)], axis=1)
    if stop_region is None:
        stop_region = jnp.zeros((num_agents, num_samples), bool)
    leaders = jax.vmap(lambda pts, ok, s, w, mask, red: leader_on_path(
        pts, ok, s, w, all_boxes, mask, red, cfg=cfg))
    gap, leader_speed = leaders(paths.points, paths.valid, agents.s, paths.width,
                                others[None, :] & not_self, stop_region)
    target = jnp.where(paths.speed_limit > 0.0, paths.speed_limit, cfg.default_speed_limit)
    accel = idm_acceleration(agents.v, target, gap, leader_speed, paths.length, cfg=cfg)
    v = jnp.maximum(agents.v + accel * dt, 0.0)
    s = agents.s + 0.5 * (agents.v + v) * dt
    return IDMAgents(s=jnp.where(active, s, agents.s), v=jnp.where(active, v, agents.v),
                     active=active)

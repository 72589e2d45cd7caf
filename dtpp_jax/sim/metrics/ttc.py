"""time_to_collision_within_bound: 1 if the time to collision exceeds 0.95 s at every step.

As nuPlan: at each step the ego box (centre, moving at the rear-axle speed |v| along its
heading) and the relevant objects (each moving at its speed |(vx, vy)| along its own
heading yaw; static objects stand still) are projected at constant velocity for
t = 0.1 .. 2.9 s; the first overlap gives the TTC (inf without one). Relevant: valid,
never in contact with the ego up to this step (an object is ignored from its first contact
on, whoever was at fault), and either ahead (within 30 deg of the ego heading, seen from
the rear axle) or not behind (within 150 deg) while the ego is not within one lane or its
rear axle is in an intersection lane.
TTC is 0 at a step with an at-fault collision, else inf while the ego speed <= 0.005 m/s.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from dtpp_jax.sim import geometry
from dtpp_jax.sim.metrics import collisions, ego_geometry, map_queries
from dtpp_jax.sim.metrics.containers import STATIC, MetricResult, Rollout
from dtpp_jax.config_sim import SimConfig


def time_to_collision(rollout: Rollout, *, cfg: SimConfig = SimConfig()):
    """(T,) s: TTC per step (inf when none within the horizon)."""
    metrics = cfg.metrics
    boxes = ego_geometry.ego_boxes(rollout, cfg=cfg)  # (T, 5)
    speed = jnp.abs(rollout.ego[:, 3])
    velocity = speed[:, None] * geometry.heading_vector(rollout.ego[:, 2])  # (T, 2)
    object_boxes = jnp.swapaxes(ego_geometry.object_boxes(rollout), 0, 1)  # (T, N, 5)
    object_speed = jnp.hypot(rollout.objects[..., 3], rollout.objects[..., 4])  # (N, T)
    object_speed = jnp.where((rollout.object_types == STATIC)[:, None], 0.0, object_speed)
    object_velocity = jnp.swapaxes(object_speed[..., None]
                                   * geometry.heading_vector(rollout.objects[..., 2]), 0, 1)
    events = collisions.collision_events(rollout, cfg=cfg)
    collided = jnp.cumsum(events.overlap, axis=1) > 0  # (N, T): first contact at or before t
    rear_axle = rollout.ego[:, :2]
    loose = (~ego_geometry.ego_within_one_lane(rollout, cfg=cfg)
             | map_queries.in_intersection(rear_axle, rollout.map))
    angle = jax.vmap(jax.vmap(geometry.angle_between, in_axes=(None, 0)))(
        rollout.ego[:, 2], object_boxes[..., :2] - rear_axle[:, None])  # (T, N)
    ahead = angle < jnp.deg2rad(metrics.ttc_ahead_deg)
    not_behind = angle <= jnp.deg2rad(metrics.ttc_behind_deg)
    relevant = (rollout.objects_valid.T & ~collided.T
                & (ahead | (not_behind & loose[:, None])))
    times = metrics.dt * jnp.arange(1, metrics.ttc_horizon_steps + 1, dtype=jnp.float32)  # (K,)
    first = jax.vmap(_first_overlap_time, in_axes=(0, 0, 0, 0, 0, None))(
        boxes, velocity, object_boxes, object_velocity, relevant, times)
    moving = speed > metrics.ttc_stopped_speed
    ttc = jnp.where(moving, first, jnp.inf)
    return jnp.where(jnp.any(events.at_fault, axis=0), 0.0, ttc)


def _first_overlap_time(box, velocity, object_boxes, object_velocity, relevant, times):
    """First projection time (s) at which the ego box (5,) overlaps a relevant object, or inf.

    object_boxes (N, 5), object_velocity (N, 2), relevant (N,), times (K,) s.
    """
    axes, reach = jax.vmap(geometry.separating_axes, in_axes=(None, 0))(box, object_boxes)  # (N, 4, ...)
    offset = object_boxes[:, :2] - box[None, :2]  # (N, 2)
    closing = object_velocity - velocity[None, :]  # (N, 2)
    along = jnp.einsum("nad,nd->na", axes, offset)  # (N, 4)
    rate = jnp.einsum("nad,nd->na", axes, closing)
    gap = jnp.abs(along[None] + rate[None] * times[:, None, None])  # (K, N, 4)
    hit = jnp.any(jnp.all(gap <= reach[None], axis=-1) & relevant[None, :], axis=-1)  # (K,)
    return jnp.where(jnp.any(hit), times[jnp.argmax(hit)], jnp.inf)


def time_to_collision_within_bound(rollout: Rollout, *,
                                   cfg: SimConfig = SimConfig()) -> MetricResult:
    """1 if TTC > ttc_bound (0.95 s) at every step, else 0. Always valid."""
    value = jnp.where(jnp.all(time_to_collision(rollout, cfg=cfg) > cfg.metrics.ttc_bound), 1.0, 0.0)
    return MetricResult(value=value, valid=jnp.array(True))

"""no_ego_at_fault_collisions: nuPlan's collision classification and score.

Each object counts once, at its first contact with the ego. At that step, in this order:
ego speed <= 0.05 m/s -> not at fault; object speed <= 0.05 m/s -> at fault; the ego's front
bumper touches the object -> at fault; the object lies more than 150 deg from the ego heading
(hit from behind) -> not at fault; otherwise (lateral) at fault only if the ego is not within
one lane. Score: 0 with any at-fault vehicle / pedestrian / bicycle collision, else
max(0, 1 - 0.5 x number of at-fault static-object collisions).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from dtpp_jax.sim import geometry
from dtpp_jax.sim.metrics import ego_geometry
from dtpp_jax.sim.metrics.containers import STATIC, MetricResult, Rollout
from dtpp_jax.config_sim import SimConfig


@struct.dataclass
class CollisionEvents:
    """Per object and step (N, T) bool: overlap, first_contact, at_fault (at first contact)."""

    overlap: jnp.ndarray
    first_contact: jnp.ndarray
    at_fault: jnp.ndarray


def collision_events(rollout: Rollout, *, cfg: SimConfig = SimConfig()) -> CollisionEvents:
    """Classify every first contact of the rollout (shapes in CollisionEvents)."""
    metrics = cfg.metrics
    overlap = ego_geometry.overlaps(rollout, cfg=cfg)
    first_contact = overlap & (jnp.cumsum(overlap, axis=1) == 1)
    boxes = ego_geometry.ego_boxes(rollout, cfg=cfg)
    objects = rollout.objects
    ego_stopped = jnp.abs(rollout.ego[:, 3]) <= metrics.stopped_speed  # (T,)
    object_stopped = jnp.hypot(objects[..., 3], objects[..., 4]) <= metrics.stopped_speed  # (N, T)
    front = jax.vmap(jax.vmap(geometry.boxes_overlap), in_axes=(None, 0))(
        _front_bumpers(boxes), ego_geometry.object_boxes(rollout))
    angle = jax.vmap(jax.vmap(geometry.angle_between), in_axes=(None, 0))(
        boxes[:, 2], objects[..., :2] - boxes[None, :, :2])
    from_behind = angle > jnp.deg2rad(metrics.rear_angle_deg)
    lateral_fault = ~ego_geometry.ego_within_one_lane(rollout, cfg=cfg)[None, :]
    fault = object_stopped | front | (~from_behind & lateral_fault)
    at_fault = first_contact & ~ego_stopped[None, :] & fault
    return CollisionEvents(overlap=overlap, first_contact=first_contact, at_fault=at_fault)


def no_ego_at_fault_collisions(rollout: Rollout, *, cfg: SimConfig = SimConfig()) -> MetricResult:
    """Score in {0, 0.5, 1}: see the module docstring. Always valid."""
    at_fault = jnp.any(collision_events(rollout, cfg=cfg).at_fault, axis=1)  # (N,)
    static = rollout.object_types == STATIC
    static_count = jnp.sum(at_fault & static)
    value = jnp.where(jnp.any(at_fault & ~static), 0.0,
                      jnp.maximum(0.0, 1.0 - cfg.metrics.static_collision_penalty * static_count))
    return MetricResult(value=value.astype(jnp.float32), valid=jnp.array(True))


def _front_bumpers(boxes):
    """The front edge of each ego box as a zero-length box (T, 5)."""
    front = boxes[:, :2] + 0.5 * boxes[:, 3:4] * geometry.heading_vector(boxes[:, 2])
    return jnp.concatenate([front, boxes[:, 2:3], jnp.zeros_like(boxes[:, 3:4]), boxes[:, 4:5]], axis=-1)

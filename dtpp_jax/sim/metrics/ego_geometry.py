"""Ego footprint quantities shared by the metrics (from the rear-axle rollout)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from dtpp_jax.sim import bicycle, geometry
from dtpp_jax.sim.metrics import map_queries
from dtpp_jax.sim.metrics.containers import Rollout
from dtpp_jax.config_sim import SimConfig

OBJECT_BOX_COLUMNS = (0, 1, 2, 5, 6)  # x, y, yaw, length, width of OBJECT_COLUMNS


def ego_boxes(rollout: Rollout, *, cfg: SimConfig = SimConfig()):
    """Centred ego boxes (T, 5) [x, y, yaw, length, width]: rollout.ego_size where given,
    else cfg.vehicle's."""
    boxes = bicycle.rear_axle_to_center_box(rollout.ego[:, :3], cfg=cfg.vehicle)
    if rollout.ego_size is None:
        return boxes
    size = jnp.broadcast_to(jnp.asarray(rollout.ego_size, boxes.dtype), boxes[:, 3:].shape)
    return jnp.concatenate([boxes[:, :3], size], axis=-1)


def ego_corners(rollout: Rollout, *, cfg: SimConfig = SimConfig()):
    """Ego corners (T, 4, 2): front-left, front-right, rear-right, rear-left."""
    return jax.vmap(geometry.box_corners)(ego_boxes(rollout, cfg=cfg))


def ego_velocity(rollout: Rollout):
    """Ego velocity vectors (T, 2) m/s (v along the heading)."""
    return rollout.ego[:, 3:4] * geometry.heading_vector(rollout.ego[:, 2])


def object_boxes(rollout: Rollout):
    """Object boxes (N, T, 5) [x, y, yaw, length, width]."""
    return rollout.objects[..., list(OBJECT_BOX_COLUMNS)]


def ego_within_one_lane(rollout: Rollout, *, cfg: SimConfig = SimConfig()):
    """(T,) bool: all four ego corners lie in one lane or in lanes connected to it."""
    return map_queries.within_one_lane(ego_corners(rollout, cfg=cfg), rollout.map)


def overlaps(rollout: Rollout, *, cfg: SimConfig = SimConfig()):
    """(N, T) bool: the ego box overlaps the (valid) object box at that step."""
    boxes = ego_boxes(rollout, cfg=cfg)
    hit = jax.vmap(jax.vmap(geometry.boxes_overlap), in_axes=(None, 0))(boxes, object_boxes(rollout))
    return hit & rollout.objects_valid

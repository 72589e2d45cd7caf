"""Scene: the fixed-shape input of one planning problem, and its ground truth.

Everything is in the ego frame at t = 0 (ego rear axle at the origin, x forward, y left,
headings relative and wrapped to (-pi, pi]); metres, seconds, m/s, radians; 10 Hz.
Every padded entity carries an explicit bool mask. A batch is a Scene whose arrays have a
leading [B] axis (shapes below are for one scene).

`validate()` is called at the boundary (readers, loaders), never inside jitted code.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from flax import struct

from dtpp_jax.config import SceneConfig

# Column layouts (documented once, used everywhere).
EGO_PAST_COLUMNS = ("x", "y", "heading", "vx", "vy", "ax", "ay")
AGENT_PAST_COLUMNS = ("x", "y", "heading", "vx", "vy", "yaw_rate", "length", "width",
                      "is_vehicle", "is_pedestrian", "is_bicycle")
LANE_COLUMNS = ("x", "y", "heading", "tl_green", "tl_yellow", "tl_red", "tl_unknown")
PATH_COLUMNS = ("x", "y", "yaw", "curvature")
TRAJ_COLUMNS = ("x", "y", "yaw", "v", "a", "curvature")


@struct.dataclass
class Scene:
    """One scene. Shapes: H history, A agents, L lanes, C crosswalks, P paths, S path samples.

    Fields:
      ego_past: (H, 7) f32, EGO_PAST_COLUMNS; velocities/accelerations in the body frame.
      agents_past: (A, H, 11) f32, AGENT_PAST_COLUMNS; positions are box centres.
      agents_past_valid: (A, H) bool, the agent was observed at that step.
      agents_valid: (A,) bool, the agent is present at t = 0 (padding otherwise).
      lanes: (L, 50, 7) f32, LANE_COLUMNS (traffic-light one-hot per point).
      lanes_valid: (L, 50) bool per point.
      crosswalks: (C, 30, 3) f32 (x, y, heading); crosswalks_valid: (C, 30) bool.
      route_lanes: (R, 50, 3) f32 (x, y, heading); route_lanes_valid: (R, 50) bool.
      paths: (P, S, 4) f32 reference paths, PATH_COLUMNS, 0.1 m arc-length spacing.
      paths_valid: (P, S) bool, a prefix of each row (a path is valid iff its first sample is).
      speed_limit: () f32, m/s.
    """

    ego_past: Any
    agents_past: Any
    agents_past_valid: Any
    agents_valid: Any
    lanes: Any
    lanes_valid: Any
    crosswalks: Any
    crosswalks_valid: Any
    route_lanes: Any
    route_lanes_valid: Any
    paths: Any
    paths_valid: Any
    speed_limit: Any

    def validate(self, cfg: SceneConfig = SceneConfig(), *, source: str = "scene") -> "Scene":
        """Check shapes, dtypes and finiteness against `cfg`; return self.

        Accepts an optional leading batch axis. Raises ValueError naming `source`, the
        field and the expected shape.
        """
        _validate_fields(self, _scene_spec(cfg), source)
        return self


@struct.dataclass
class GroundTruth:
    """Recorded future of one scene (training targets, open-loop evaluation).

    Fields:
      ego_future: (80, 3) f32 (x, y, heading), t = 0.1 .. 8.0 s; ego_future_valid: (80,) bool.
      agents_future: (A, 80, 3) f32 box-centre (x, y, heading); agents_future_valid: (A, 80).
    """

    ego_future: Any
    ego_future_valid: Any
    agents_future: Any
    agents_future_valid: Any

    def validate(self, cfg: SceneConfig = SceneConfig(), *, source: str = "ground truth"):
        _validate_fields(self, _truth_spec(cfg), source)
        return self


@struct.dataclass
class Sample:
    """A training / evaluation example: the scene and what happened next."""

    scene: Scene
    truth: GroundTruth

    def validate(self, cfg: SceneConfig = SceneConfig(), *, source: str = "sample"):
        self.scene.validate(cfg, source=source)
        self.truth.validate(cfg, source=source)
        return self


def _scene_spec(c: SceneConfig) -> dict[str, tuple[tuple[int, ...], type]]:
    return {
        "ego_past": ((c.history_steps, 7), np.floating),
        "agents_past": ((c.num_agents, c.history_steps, 11), np.floating),
        "agents_past_valid": ((c.num_agents, c.history_steps), np.bool_),
        "agents_valid": ((c.num_agents,), np.bool_),
        "lanes": ((c.num_lanes, c.lane_points, 7), np.floating),
        "lanes_valid": ((c.num_lanes, c.lane_points), np.bool_),
        "crosswalks": ((c.num_crosswalks, c.crosswalk_points, 3), np.floating),
        "crosswalks_valid": ((c.num_crosswalks, c.crosswalk_points), np.bool_),
        "route_lanes": ((c.num_route_lanes, c.route_points, 3), np.floating),
        "route_lanes_valid": ((c.num_route_lanes, c.route_points), np.bool_),
        "paths": ((c.num_paths, c.path_samples, 4), np.floating),
        "paths_valid": ((c.num_paths, c.path_samples), np.bool_),
        "speed_limit": ((), np.floating),
    }


def _truth_spec(c: SceneConfig) -> dict[str, tuple[tuple[int, ...], type]]:
    return {
        "ego_future": ((c.future_steps, 3), np.floating),
        "ego_future_valid": ((c.future_steps,), np.bool_),
        "agents_future": ((c.num_agents, c.future_steps, 3), np.floating),
        "agents_future_valid": ((c.num_agents, c.future_steps), np.bool_),
    }


def _validate_fields(obj: Any, spec: dict, source: str) -> None:
    batch_shape = None
    for name, (shape, kind) in spec.items():
        value = np.asarray(getattr(obj, name))
        lead = value.shape[: value.ndim - len(shape)] if value.ndim >= len(shape) else None
        if lead is None or value.shape[len(lead):] != shape or len(lead) > 1:
            raise ValueError(f"{source}: field {name!r} has shape {value.shape}, expected "
                             f"{shape} (optionally with one leading batch axis)")
        if batch_shape is None:
            batch_shape = lead
        elif lead != batch_shape:
            raise ValueError(f"{source}: field {name!r} has batch shape {lead}, other fields "
                             f"have {batch_shape}")
        if not np.issubdtype(value.dtype, kind):
            raise ValueError(f"{source}: field {name!r} has dtype {value.dtype}, expected "
                             f"{'bool' if kind is np.bool_ else 'float'}")
        if kind is np.floating and not np.all(np.isfinite(value)):
            raise ValueError(f"{source}: field {name!r} contains NaN or Inf")


def stack(items: list[Any]) -> Any:
    """Stack a list of Scenes / GroundTruths / Samples into one with a leading [B] axis."""
    import jax

    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *items)


def index(batch: Any, i: int) -> Any:
    """The i-th element of a batched pytree."""
    import jax

    return jax.tree_util.tree_map(lambda x: x[i], batch)


def field_names(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))

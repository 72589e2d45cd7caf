"""Inputs and outputs of the closed-loop metrics: Rollout, MetricMap, MetricResult.

World frame, metres, seconds, m/s, radians. A rollout has a fixed number T of steps at
`MetricsConfig.dt`; every padded entity has an explicit bool mask. `validate()` runs on the
host at the boundary (numpy), never inside jitted code.

Map approximation (documented once): the drivable area is the union of lane strips (points
within a lane's half width of its centreline) and optional drivable polygons. "Within one
lane" means all four ego corners lie in one lane or in lanes connected to it end-to-start.
"""
from __future__ import annotations

from typing import Any

import numpy as np
from flax import struct

# Object types (Rollout.object_types).
VEHICLE, PEDESTRIAN, BICYCLE, STATIC = 0, 1, 2, 3
EGO_COLUMNS = ("x", "y", "yaw", "v", "accel", "yaw_rate")  # rear axle
OBJECT_COLUMNS = ("x", "y", "yaw", "vx", "vy", "length", "width")  # box centre, world velocity


@struct.dataclass
class MetricResult:
    """One metric on one rollout: value () f32 in [0, 1] (TTC metric: 0/1), valid () bool."""

    value: Any
    valid: Any


@struct.dataclass
class MetricMap:
    """Map for the metrics. L lanes of Q points, G drivable polygons of V vertices.

    Fields:
      lane_centerlines: (L, Q, 2) f32 m, in the direction of travel.
      lane_half_widths: (L, Q) f32 m, per centreline point.
      lane_valid: (L, Q) bool, a prefix of each row (>= 2 points for a usable lane).
      lane_in_intersection: (L,) bool, the lane is an intersection connector.
      drivable_polygons: (G, V, 2) f32 m, extra drivable area (G >= 1: pass one all-invalid
        polygon when there is none).
      drivable_polygons_valid: (G, V) bool, a prefix of each row (>= 3 for a usable polygon).
    """

    lane_centerlines: Any
    lane_half_widths: Any
    lane_valid: Any
    lane_in_intersection: Any
    drivable_polygons: Any
    drivable_polygons_valid: Any


@struct.dataclass
class Rollout:
    """One simulated scenario of T steps with N other objects.

    Fields:
      ego: (T, 6) f32, EGO_COLUMNS, the simulated ego at its rear axle.
      objects: (N, T, 7) f32, OBJECT_COLUMNS (log replay or IDM agents).
      object_types: (N,) int32, VEHICLE / PEDESTRIAN / BICYCLE / STATIC.
      objects_valid: (N, T) bool, the object exists at that step.
      expert: (T, 3) f32 rear-axle x, y, yaw of the logged ego.
      speed_limit: (T,) f32 m/s at the ego's position; speed_limit_valid: (T,) bool.
      route: (R, 2) f32 centreline of the expert's route; route_valid: (R,) bool prefix.
      map: MetricMap.
      ego_size: (2,) f32 length, width (m) of the ego box, or None for SimConfig.vehicle's
        (the closed loop passes the test vehicle's recorded box: any vehicle can be the ego).
    """

    ego: Any
    objects: Any
    object_types: Any
    objects_valid: Any
    expert: Any
    speed_limit: Any
    speed_limit_valid: Any
    route: Any
    route_valid: Any
    map: MetricMap
    ego_size: Any = None

    def validate(self, *, source: str = "rollout") -> "Rollout":
        """Check shapes, dtypes and finiteness (host side); return self. Raises ValueError."""
        steps = _leading(self.ego, 2, 1)[0]
        count = _leading(self.objects, 3, 1)[0]
        lanes = _leading(self.map.lane_centerlines, 3, 2)
        polygons = _leading(self.map.drivable_polygons, 3, 2)
        route = _leading(self.route, 2, 1)[0]
        spec = {
            "ego": (self.ego, (steps, 6), float), "objects": (self.objects, (count, steps, 7), float),
            "object_types": (self.object_types, (count,), int),
            "objects_valid": (self.objects_valid, (count, steps), bool),
            "expert": (self.expert, (steps, 3), float), "speed_limit": (self.speed_limit, (steps,), float),
            "speed_limit_valid": (self.speed_limit_valid, (steps,), bool),
            "route": (self.route, (route, 2), float), "route_valid": (self.route_valid, (route,), bool),
            "map.lane_centerlines": (self.map.lane_centerlines, lanes + (2,), float),
            "map.lane_half_widths": (self.map.lane_half_widths, lanes, float),
            "map.lane_valid": (self.map.lane_valid, lanes, bool),
            "map.lane_in_intersection": (self.map.lane_in_intersection, lanes[:1], bool),
            "map.drivable_polygons": (self.map.drivable_polygons, polygons + (2,), float),
            "map.drivable_polygons_valid": (self.map.drivable_polygons_valid, polygons, bool),
        }
        for name, (value, shape, kind) in spec.items():
            _check_field(source, name, np.asarray(value), shape, kind)
        return self


def _leading(value, ndim, count):
    """The first `count` sizes of an array expected to have `ndim` axes (-1 when it has not)."""
    shape = np.shape(value)
    return tuple(shape[:count]) if len(shape) == ndim else (-1,) * count


def _check_field(source, name, value, shape, kind):
    if value.shape != shape or -1 in shape:
        raise ValueError(f"{source}: field {name!r} has shape {value.shape}, expected {shape} "
                         "(T steps, N objects, R route points, L x Q lanes, G x V polygon vertices)")
    expected = {float: np.floating, int: np.integer, bool: np.bool_}[kind]
    if not np.issubdtype(value.dtype, expected):
        raise ValueError(f"{source}: field {name!r} has dtype {value.dtype}, expected {kind.__name__}")
    if kind is float and not np.all(np.isfinite(value)):
        raise ValueError(f"{source}: field {name!r} contains NaN or Inf")

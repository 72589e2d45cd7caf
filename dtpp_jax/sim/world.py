"""Closed-loop worlds (host side, numpy): one ScenarioNet scenario as fixed, padded arrays.

The closed-loop evaluator runs one `lax.scan` over 0.1 s steps, vmapped over scenes, and
rebuilds the planner's Scene from these arrays at every step (dtpp_jax.sim.features). So a
scenario becomes a `SimScenario`: every object's log, the ego's log, the lanes near the ego's
whole log (whole polylines, so the per-step cut matches dtpp_jax.data.scenarionet.cut_sample),
traffic lights per step, crosswalks, the expert route and the reference paths built ONCE at
t0 along the route (like PDM-Closed) and re-cut at the ego every step.

Frame: the scenario's map frame shifted by `origin` (the ego rear axle at t0 rounded to whole
metres, exact in float32), so float32 coordinates keep sub-millimetre precision. x, y in m,
headings in rad wrapped to (-pi, pi], velocities in m/s (world frame unless said otherwise).
Time: world step i is log step t0 - H + i (H = scene_cfg.history_steps), so t0 is step H and
the arrays hold T = H + 1 + num_steps steps; steps outside the log are invalid (zeros).

Selection rules (documented once): objects (vehicles, pedestrians, cyclists, cones and
barriers; never the ego) that come within `object_radius_m` of the ego's logged centre over
the window; lanes (drivable types, as cut_sample) and crosswalks within `map_radius_m` of the
ego's logged rear axle from t0 to the end of the window. When more exist than the maxima, the
nearest are kept and the excess is counted in `truncated` (never silently): see
TRUNCATION_KINDS and `truncation_report`.

Drivable map (dtpp_jax.sim.drivable_map): every lane point carries a half width from the
source where it has one (native Waymo `width`, nuScenes lane polygons, SUMO `lane_width_m`),
else drivable_map.DEFAULT_HALF_WIDTH_M (1.75 m), with a mask of which are known; the road
corridors of the lanes near the ego's logged path from t0 (the lane centrelines widened to the
road edges, capped) are the drivable polygons, as quads.

The builder is dtpp_jax.sim.world_builder.sim_scenario_from_scenarionet; the reference paths
and the expert route come from dtpp_jax.sim.world_paths.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import jax
import numpy as np
from flax import struct

from dtpp_jax.sim import drivable_map

EGO_LOG_COLUMNS = ("x", "y", "heading", "vx", "vy", "ax", "ay")  # rear axle; body-frame v, a
OBJECT_COLUMNS = ("x", "y", "heading", "vx", "vy", "length", "width")  # centre; world v
TRUNCATION_KINDS = ("objects", "lanes", "lane_points", "successors", "crosswalks",
                    "route_points", "drivable_polygons")
NO_LANE = -1  # successor padding / missing index


@struct.dataclass
class SimScenario:
    """One scenario for closed-loop simulation. T steps, N objects, L lanes of Q points,
    C crosswalks, P paths of S_world samples, R route points; world frame (module docstring).

    Fields:
      origin: (2,) f32 m, map-frame position of the world origin.
      t0_index: () int32, world step of t0 (= H). history_available: () int32, log steps
        that exist before t0 (<= H).
      ego_log: (T, 7) f32 EGO_LOG_COLUMNS, logged ego at its rear axle; vx, vy, ax, ay in
        the body frame of each step. ego_center: (T, 3) f32 box centre x, y, heading.
      ego_size: (2,) f32 length, width (m): the ego's recorded box (the closed loop simulates
        and scores the test vehicle with it), nuPlan's car where the record has none.
        ego_valid: (T,) bool.
      objects: (N, T, 7) f32 OBJECT_COLUMNS. objects_valid: (N, T) bool.
      object_types: (N, 3) f32 one-hot [vehicle, pedestrian, bicycle] (zero: static/padding).
      objects_static: (N,) bool cones / barriers. objects_present: (N,) bool, a real row.
      object_track: (N,) int32 index into the prepared scenario's tracks (-1 padding).
      lanes: (L, Q, 3) f32 x, y, heading of the segment leaving each point.
      lanes_valid: (L, Q) bool, a prefix (>= 2 points for a real lane).
      lane_index: (L,) int32 index into the prepared scenario's lanes (-1 padding).
      lane_speed_limit: (L,) f32 m/s (0 when unknown); lane_speed_limit_valid: (L,) bool.
      lane_lights: (L, T, 4) bool traffic-light one-hot [green, yellow, red, unknown].
      lane_successors: (L, max_successors) int32 world lane rows, -1 padding.
      lane_on_route: (L,) bool, the expert drives along it (or a recorded neighbour).
      lane_half_widths: (L, Q) f32 m, half width at each lane point (the default 1.75 m where
        the source has none); lane_half_width_known: (L, Q) bool, from the source.
      crosswalks: (C, Qc, 3) f32 closed outline resampled to Qc = crosswalk_points (x, y,
        heading); crosswalks_valid: (C, Qc) bool.
      drivable_polygons: (G, 4, 2) f32 road-corridor quads x, y (module docstring);
        drivable_polygons_valid: (G, 4) bool, whole rows (padding all False).
      paths: (P, S_world, 4) f32 [x, y, yaw, curvature] every 0.1 m, built at t0 from the
        ego pose; paths_valid: (P, S_world) bool prefix.
      route: (R, 2) f32 expert route centreline (route_spacing_m); route_valid: (R,) bool.
      truncated: (len(TRUNCATION_KINDS),) int32, entities dropped or resampled per kind.
    """

    origin: Any
    t0_index: Any
    history_available: Any
    ego_log: Any
    ego_center: Any
    ego_size: Any
    ego_valid: Any
    objects: Any
    objects_valid: Any
    object_types: Any
    objects_static: Any
    objects_present: Any
    object_track: Any
    lanes: Any
    lanes_valid: Any
    lane_index: Any
    lane_speed_limit: Any
    lane_speed_limit_valid: Any
    lane_lights: Any
    lane_successors: Any
    lane_on_route: Any
    lane_half_widths: Any
    lane_half_width_known: Any
    crosswalks: Any
    crosswalks_valid: Any
    drivable_polygons: Any
    drivable_polygons_valid: Any
    paths: Any
    paths_valid: Any
    route: Any
    route_valid: Any
    truncated: Any

    def validate(self, *, source: str = "sim scenario") -> "SimScenario":
        """Check shapes, dtypes and finiteness (host side, optional leading batch axis);
        return self. Raises ValueError naming `source`, the field and the expected shape."""
        _validate(self, source)
        return self


def truncation_report(world: SimScenario) -> dict[str, int]:
    """{kind: count} of what the maxima dropped (summed over a batch)."""
    counts = np.asarray(world.truncated).reshape(-1, len(TRUNCATION_KINDS)).sum(axis=0)
    return {kind: int(c) for kind, c in zip(TRUNCATION_KINDS, counts)}


def stack_scenarios(worlds: Sequence[SimScenario]) -> SimScenario:
    """Stack SimScenarios of equal padded sizes into one with a leading [B] axis.

    Raises ValueError naming the first field whose shape differs (same cfg and num_steps
    are needed) and for an empty list.
    """
    if not worlds:
        raise ValueError("stack_scenarios: empty list of SimScenarios")
    names = [f.name for f in dataclasses.fields(SimScenario)]
    for i, world in enumerate(worlds[1:], start=1):
        for name in names:
            a, b = np.shape(getattr(worlds[0], name)), np.shape(getattr(world, name))
            if a != b:
                raise ValueError(f"stack_scenarios: field {name!r} of scenario {i} has shape "
                                 f"{b}, scenario 0 has {a} (use one WorldConfig and num_steps)")
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *worlds)


# ------------------------------------------------------------------------------ checking


def _validate(world: SimScenario, source: str) -> None:
    """Shapes follow from ego_log (T), objects (N), lanes (L, Q), lane_successors (M),
    crosswalks (C, Qc), paths (P, S), route (R) and drivable_polygons (G, V), each checked
    first for its rank; half widths must be > 0."""
    lead = np.ndim(world.ego_log) - 2
    if lead not in (0, 1):
        raise ValueError(f"{source}: field 'ego_log' has shape {np.shape(world.ego_log)}, "
                         f"expected (T, 7) (optionally with one leading batch axis)")
    base = {"objects": 3, "lanes": 3, "lane_successors": 2, "crosswalks": 3, "paths": 3,
            "route": 2, "drivable_polygons": 3}
    for name, rank in base.items():
        if np.ndim(getattr(world, name)) != lead + rank:
            raise ValueError(f"{source}: field {name!r} has shape "
                             f"{np.shape(getattr(world, name))}, expected rank {rank} "
                             f"(+{lead} batch)")
    size = lambda name, axis: np.shape(getattr(world, name))[lead + axis]  # noqa: E731
    t, n, m = size("ego_log", 0), size("objects", 0), size("lane_successors", 1)
    lanes, q = size("lanes", 0), size("lanes", 1)
    c, qc, p, s, r = (size("crosswalks", 0), size("crosswalks", 1), size("paths", 0),
                      size("paths", 1), size("route", 0))
    g, v = size("drivable_polygons", 0), size("drivable_polygons", 1)
    f, b, i = np.floating, np.bool_, np.integer
    spec = {
        "origin": ((2,), f), "t0_index": ((), i), "history_available": ((), i),
        "ego_log": ((t, 7), f), "ego_center": ((t, 3), f), "ego_size": ((2,), f),
        "ego_valid": ((t,), b), "objects": ((n, t, 7), f), "objects_valid": ((n, t), b),
        "object_types": ((n, 3), f), "objects_static": ((n,), b),
        "objects_present": ((n,), b), "object_track": ((n,), i),
        "lanes": ((lanes, q, 3), f), "lanes_valid": ((lanes, q), b),
        "lane_index": ((lanes,), i), "lane_speed_limit": ((lanes,), f),
        "lane_speed_limit_valid": ((lanes,), b), "lane_lights": ((lanes, t, 4), b),
        "lane_successors": ((lanes, m), i), "lane_on_route": ((lanes,), b),
        "lane_half_widths": ((lanes, q), f), "lane_half_width_known": ((lanes, q), b),
        "drivable_polygons": ((g, v, 2), f), "drivable_polygons_valid": ((g, v), b),
        "crosswalks": ((c, qc, 3), f), "crosswalks_valid": ((c, qc), b),
        "paths": ((p, s, 4), f), "paths_valid": ((p, s), b), "route": ((r, 2), f),
        "route_valid": ((r,), b), "truncated": ((len(TRUNCATION_KINDS),), i)}
    batch = np.shape(world.ego_log)[:lead]
    for name, (shape, kind) in spec.items():
        value = np.asarray(getattr(world, name))
        if value.shape != batch + shape:
            raise ValueError(f"{source}: field {name!r} has shape {value.shape}, expected "
                             f"{batch + shape}")
        if not np.issubdtype(value.dtype, kind):
            raise ValueError(f"{source}: field {name!r} has dtype {value.dtype}, expected "
                             f"{kind.__name__}")
        if kind is f and not np.all(np.isfinite(value)):
            raise ValueError(f"{source}: field {name!r} contains NaN or Inf")
    if np.any(np.asarray(world.lane_half_widths) <= 0.0):
        raise ValueError(f"{source}: field 'lane_half_widths' has values <= 0 (expected m > 0, "
                         f"{drivable_map.DEFAULT_HALF_WIDTH_M} where unknown)")

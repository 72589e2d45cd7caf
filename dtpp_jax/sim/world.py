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
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Sequence

import jax
import numpy as np
from flax import struct

from dtpp_jax.config import PlannerConfig, SceneConfig
from dtpp_jax.data import paths
from dtpp_jax.data import scenario_arrays, scenario_format, scene_features
from dtpp_jax.data import scenarionet as sn
from dtpp_jax.data.path_search import SMOOTHING_WINDOW_M, smoothed_lane
from dtpp_jax.data.polylines import heading_and_curvature, resample_polyline
from dtpp_jax.geometry import vectors_to_frame, wrap_angle
from dtpp_jax.sim import drivable_map
from dtpp_jax.sim.sim_config import VehicleConfig

EGO_LOG_COLUMNS = ("x", "y", "heading", "vx", "vy", "ax", "ay")  # rear axle; body-frame v, a
OBJECT_COLUMNS = ("x", "y", "heading", "vx", "vy", "length", "width")  # centre; world v
TRUNCATION_KINDS = ("objects", "lanes", "lane_points", "successors", "crosswalks",
                    "route_points", "drivable_polygons")
NO_LANE = -1  # successor padding / missing index
_UNKNOWN_LIGHT = 3  # column of "unknown" in [green, yellow, red, unknown]
ROUTE_BACK_M = 10.0  # the expert route starts this far behind the ego (reversing shows)
ROUTE_AHEAD_M = 50.0  # ... and runs on straight past the expert's last position
EXTEND_MATCH_DISTANCE_M = 1.5  # a path end lies on a lane within this distance
EXTEND_MATCH_HEADING_RAD = np.pi / 6
MIN_EGO_BOX_M = 0.5  # a recorded ego box smaller than this in length or width is not used


@dataclasses.dataclass(frozen=True, kw_only=True)
class WorldConfig:
    """Padded maxima and selection radii of a SimScenario.

    The defaults cover the shared ScenarioNet scenes (at most 211 objects and 253 lanes
    within 100 m of the ego's log, 16 crosswalks, 6 successors); two Waymo lanes of 549 and
    736 points are resampled to `lane_points` (counted as 'lane_points').
    """

    max_objects: int = 256  # N
    max_lanes: int = 256  # L
    lane_points: int = 512  # Q, whole lane centre lines (longer ones are resampled)
    max_successors: int = 8
    max_crosswalks: int = 32  # C
    path_samples: int = 3000  # S_world: 300 m at 0.1 m, covers a 15 s rollout + horizon
    route_points: int = 1200  # R, expert route centreline
    route_spacing_m: float = 0.5
    object_radius_m: float = 150.0
    map_radius_m: float = 100.0  # 80 m scene radius + room for the ego to leave its log
    route_lookahead_steps: int = 80  # route lanes: matched up to this far past the window
    max_drivable_polygons: int = 1024  # G road-corridor quads (the shared scenes need <= 813)
    corridor_spacing_m: float = 2.0  # lane samples of the corridors, at most this far apart
    corridor_cap_m: float = 5.0  # the widest a corridor reaches either side of its lane
    drivable_radius_m: float = 20.0  # corridors kept within this of the ego's logged path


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


# ------------------------------------------------------------------------------ builder


def sim_scenario_from_scenarionet(scenario: Mapping | sn.PreparedScenario, *, num_steps: int,
                                  t0: int | None = None, ego_id: str | None = None,
                                  cfg: WorldConfig = WorldConfig(),
                                  scene_cfg: SceneConfig = SceneConfig(),
                                  planner_cfg: PlannerConfig = PlannerConfig(),
                                  rear_axle_offset_m: float = scenario_format.REAR_AXLE_OFFSET_M,
                                  source: str = "scenario") -> SimScenario:
    """A SimScenario of `num_steps` simulation steps after t0 (module docstring for rules).

    Args:
      scenario: a ScenarioNet dict or a PreparedScenario (dtpp_jax.data.scenarionet).
      num_steps: simulated steps of 0.1 s after t0 (log steps past the log end are invalid).
      t0: log step of the simulation start; default the scenario's current_time_index, else
        the first step with a full history (H - 1), as sample_windows.
      ego_id: the ego track; default the recorded SDC.
    Returns: SimScenario (shapes in its docstring), validated.
    Raises ValueError naming the source for a missing ego, an ego not observed at t0, a t0
      outside the log, or a negative num_steps.
    """
    prep = scenario if isinstance(scenario, sn.PreparedScenario) else sn.prepare_scenario(
        scenario, source=source)
    tracks = prep.tracks
    ego_id = prep.sdc_id if ego_id is None else ego_id
    if ego_id is None or ego_id not in tracks.ids:
        raise ValueError(f"{prep.source}: ego track {ego_id!r} not found (pass ego_id)")
    if t0 is None:
        t0 = prep.current_index if prep.current_index is not None else \
            scene_cfg.history_steps - 1
    if not 0 <= t0 < prep.steps or num_steps < 0:
        raise ValueError(f"{prep.source}: t0={t0} must lie in [0, {prep.steps}) and "
                         f"num_steps={num_steps} must be >= 0")
    ego = tracks.ids.index(ego_id)
    if not tracks.valid[ego, t0]:
        raise ValueError(f"{prep.source}: ego {ego_id!r} is not observed at step t0={t0}")
    pre = scene_cfg.history_steps
    steps = np.arange(t0 - pre, t0 + num_steps + 1)  # log step of every world step
    rear = scene_features.rear_axle(tracks.xy[ego], tracks.heading[ego], rear_axle_offset_m)  # map frame
    origin = np.round(rear[t0])
    ego_part = _ego_log(tracks, ego, rear, origin, steps)
    driven = rear[steps[(steps >= t0) & ego_part["ego_valid"]]]  # from t0 on, map frame
    route_lanes = scene_features.route_lanes(prep.lanes, tracks, ego, t0, np.arange(
        t0 + 1, t0 + 1 + num_steps + cfg.route_lookahead_steps))
    objects, object_cut = _objects(tracks, ego, steps, origin, cfg)
    lanes, lane_cuts = _lanes(prep.lanes, steps, origin, driven, route_lanes, cfg,
                              prep.map_features, prep.source)
    drivable, drivable_cut = _drivable_polygons(prep, origin, driven, cfg)
    crosswalks, crosswalk_cut = _crosswalks(prep.crosswalks, origin, driven, cfg, scene_cfg)
    pose = np.array([*(rear[t0] - origin), wrap_angle(tracks.heading[ego, t0])])
    ref = _world_paths(prep, tracks, ego, t0, pose, origin, route_lanes, cfg, scene_cfg,
                       planner_cfg)
    route, route_valid, route_cut = _expert_route(ego_part["ego_log"], ego_part["ego_valid"],
                                                  pre, cfg)
    world = SimScenario(
        origin=origin.astype(np.float32), t0_index=np.int32(pre),
        history_available=np.int32(min(t0, pre)), **ego_part, **objects, **lanes,
        **crosswalks, **drivable, paths=ref.paths, paths_valid=ref.valid, route=route,
        route_valid=route_valid,
        truncated=np.array([object_cut, *lane_cuts, crosswalk_cut, route_cut, drivable_cut],
                           np.int32))
    return world.validate(source=f"{prep.source} (ego {ego_id}, t0={t0})")


def _log_index(steps: np.ndarray, total: int) -> tuple[np.ndarray, np.ndarray]:
    """Clipped log indices (T,) and whether each world step lies inside the log (T,)."""
    inside = (steps >= 0) & (steps < total)
    return np.clip(steps, 0, total - 1), inside


def _ego_log(tracks, ego: int, rear: np.ndarray, origin: np.ndarray, steps: np.ndarray
             ) -> dict[str, np.ndarray]:
    """Ego fields of SimScenario; rear (T_log, 2) is the map-frame rear axle."""
    idx, inside = _log_index(steps, tracks.valid.shape[1])
    valid = inside & tracks.valid[ego, idx]
    heading = tracks.heading[ego, idx]
    body_v = vectors_to_frame(tracks.velocity[ego, idx], heading)
    body_a = vectors_to_frame(tracks.accel[ego, idx], heading)
    wrapped = wrap_angle(heading)[:, None]
    log = np.concatenate([rear[idx] - origin, wrapped, body_v, body_a], axis=1)
    centre = np.concatenate([tracks.xy[ego, idx] - origin, wrapped], axis=1)
    size = tracks.size[ego, int(np.flatnonzero(tracks.valid[ego])[-1])]
    if not np.all(size > MIN_EGO_BOX_M):  # no usable recorded box: nuPlan's car
        size = np.array([VehicleConfig().length, VehicleConfig().width])
    return {"ego_log": np.where(valid[:, None], log, 0.0).astype(np.float32),
            "ego_center": np.where(valid[:, None], centre, 0.0).astype(np.float32),
            "ego_size": size.astype(np.float32), "ego_valid": valid}


def _keep_nearest(distance: np.ndarray, radius: float, count: int) -> tuple[np.ndarray, int]:
    """Indices (ascending) of the entries within `radius`, the `count` nearest when more;
    and how many within the radius were dropped."""
    inside = np.flatnonzero(distance <= radius)
    if len(inside) <= count:
        return inside, 0
    nearest = inside[np.argsort(distance[inside], kind="stable")[:count]]
    return np.sort(nearest), len(inside) - count


def _pad(x: np.ndarray, count: int, fill: Any = 0) -> np.ndarray:
    out = np.full((count,) + x.shape[1:], fill, x.dtype)
    out[: len(x)] = x
    return out


def _min_distance(points: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(M,) distance from each of points (M, 2) to the nearest of targets (K >= 1, 2)."""
    centre = targets.mean(axis=0)  # centred, so |a|^2 + |b|^2 - 2ab cancels little
    p, q = points - centre, targets - centre
    squared = np.sum(p ** 2, 1)[:, None] + np.sum(q ** 2, 1)[None, :] - 2.0 * p @ q.T
    return np.sqrt(np.maximum(squared.min(axis=1), 0.0))


def _objects(tracks, ego: int, steps: np.ndarray, origin: np.ndarray, cfg: WorldConfig
             ) -> tuple[dict[str, np.ndarray], int]:
    """Object fields of SimScenario and the count dropped by cfg.max_objects."""
    idx, inside = _log_index(steps, tracks.valid.shape[1])
    kinds = tracks.kinds
    rows = np.flatnonzero((kinds >= 0) | (kinds == scenario_arrays.STATIC_KIND))
    rows = rows[rows != ego]
    valid = tracks.valid[rows][:, idx] & inside[None]
    both = valid & tracks.valid[ego, idx][None]
    gap = np.linalg.norm(tracks.xy[rows][:, idx] - tracks.xy[ego, idx][None], axis=-1)
    keep, cut = _keep_nearest(np.where(both, gap, np.inf).min(axis=1, initial=np.inf),
                              cfg.object_radius_m, cfg.max_objects)
    rows, valid = rows[keep], valid[keep]
    states = np.concatenate([
        tracks.xy[rows][:, idx] - origin, wrap_angle(tracks.heading[rows][:, idx])[..., None],
        tracks.velocity[rows][:, idx], tracks.size[rows][:, idx]], axis=-1)
    states = np.where(valid[..., None], states, 0.0).astype(np.float32)
    types = np.zeros((len(rows), 3), np.float32)
    agent = kinds[rows] >= 0
    types[np.flatnonzero(agent), kinds[rows][agent]] = 1.0
    n = cfg.max_objects
    return {"objects": _pad(states, n), "objects_valid": _pad(valid, n),
            "object_types": _pad(types, n),
            "objects_static": _pad(kinds[rows] == scenario_arrays.STATIC_KIND, n),
            "objects_present": _pad(np.ones(len(rows), bool), n),
            "object_track": _pad(rows.astype(np.int32), n, NO_LANE)}, cut


def _lanes(lanes, steps: np.ndarray, origin: np.ndarray, driven: np.ndarray,
           route: list[int], cfg: WorldConfig, features: Mapping, source: str
           ) -> tuple[dict[str, np.ndarray], list[int]]:
    """Lane fields of SimScenario and the counts [lanes, lane_points, successors] cut.
    features: the map features (lane widths are read from those of lanes.ids)."""
    count, q = cfg.max_lanes, cfg.lane_points
    if len(lanes.ids):
        nearest = np.minimum.reduceat(_min_distance(lanes.points, driven), lanes.starts)
    else:
        nearest = np.zeros((0,))
    keep, lane_cut = _keep_nearest(nearest, cfg.map_radius_m, count)
    row_of = {int(k): r for r, k in enumerate(keep)}
    idx, inside = _log_index(steps, lanes.light_at.shape[1] if len(lanes.ids) else 1)
    out = {"lanes": np.zeros((count, q, 3), np.float32),
           "lanes_valid": np.zeros((count, q), bool),
           "lane_index": np.full((count,), NO_LANE, np.int32),
           "lane_speed_limit": np.zeros((count,), np.float32),
           "lane_speed_limit_valid": np.zeros((count,), bool),
           "lane_lights": np.zeros((count, len(steps), 4), bool),
           "lane_successors": np.full((count, cfg.max_successors), NO_LANE, np.int32),
           "lane_on_route": np.zeros((count,), bool),
           "lane_half_widths": np.full((count, q), drivable_map.DEFAULT_HALF_WIDTH_M, np.float32),
           "lane_half_width_known": np.zeros((count, q), bool)}
    out["lane_lights"][..., _UNKNOWN_LIGHT] = True
    resampled = successor_cut = 0
    route_set = set(int(k) for k in route)
    for r, k in enumerate(keep):
        xy = lanes.polylines[k] - origin
        feature = features.get(lanes.ids[k]) if features else None
        half, known = (drivable_map.lane_half_widths(
            feature, lanes.polylines[k], where=f"{source}: map_features[{lanes.ids[k]!r}]")
            if feature is not None else _unknown_widths(len(xy)))
        if len(xy) > q:
            half, known = _resampled_widths(xy, half, known, q)
            xy, heading = scene_features.resample(xy, q)  # by arc length, ends kept
            resampled += 1
        else:
            heading = scenario_arrays.segment_headings(xy)
        out["lane_half_widths"][r, : len(xy)] = half
        out["lane_half_width_known"][r, : len(xy)] = known
        out["lanes"][r, : len(xy)] = np.concatenate([xy, heading[:, None]], axis=1)
        out["lanes_valid"][r, : len(xy)] = True
        out["lane_index"][r] = k
        limit = lanes.speed_limit[k]
        out["lane_speed_limit"][r] = limit if np.isfinite(limit) else 0.0
        out["lane_speed_limit_valid"][r] = np.isfinite(limit)
        light = np.where(inside, lanes.light_at[k, idx], _UNKNOWN_LIGHT)
        out["lane_lights"][r] = np.eye(4, dtype=bool)[light]
        nexts = [row_of[j] for j in lanes.successors[k] if j in row_of]
        successor_cut += max(0, len(nexts) - cfg.max_successors)
        nexts = nexts[: cfg.max_successors]
        out["lane_successors"][r, : len(nexts)] = nexts
        out["lane_on_route"][r] = int(k) in route_set
    return out, [lane_cut, resampled, successor_cut]


def _unknown_widths(count: int) -> tuple[np.ndarray, np.ndarray]:
    """(count,) default half widths, (count,) all unknown (a lane without its feature)."""
    return np.full(count, drivable_map.DEFAULT_HALF_WIDTH_M), np.zeros(count, bool)


def _resampled_widths(xy: np.ndarray, half: np.ndarray, known: np.ndarray, count: int
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Half widths (count,) and known mask (count,) at the arc-length samples of
    scene_features.resample(xy, count): known where the nearer source point is, its width then
    interpolated between known source points only (the default never blends in)."""
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    targets = np.linspace(0.0, along[-1], count)
    known_out = np.interp(targets, along, known.astype(np.float64)) >= 0.5
    if not known.any():
        return np.full(count, drivable_map.DEFAULT_HALF_WIDTH_M), known_out
    widths = np.interp(targets, along[known], half[known])
    return np.where(known_out, widths, drivable_map.DEFAULT_HALF_WIDTH_M), known_out


def _drivable_polygons(prep, origin: np.ndarray, driven: np.ndarray, cfg: WorldConfig
                       ) -> tuple[dict[str, np.ndarray], int]:
    """Road-corridor quads near the ego's logged path (drivable_map.corridor_quads), padded
    to cfg.max_drivable_polygons, and the count dropped by that maximum."""
    quads, cut = drivable_map.corridor_quads(
        prep.lanes.polylines, drivable_map.road_edges(prep.map_features), driven,
        count=cfg.max_drivable_polygons, spacing=cfg.corridor_spacing_m,
        cap=cfg.corridor_cap_m, radius=cfg.drivable_radius_m)
    g = max(cfg.max_drivable_polygons, 1)  # the metrics want G >= 1 (padding is invalid)
    return {"drivable_polygons": _pad((quads - origin).astype(np.float32), g),
            "drivable_polygons_valid": _pad(np.ones(quads.shape[:2], bool), g)}, cut


def _crosswalks(polygons: list[np.ndarray], origin: np.ndarray, driven: np.ndarray,
                cfg: WorldConfig, scene_cfg: SceneConfig) -> tuple[dict[str, np.ndarray], int]:
    """Crosswalk outlines closed and resampled as cut_sample does (it resamples in the ego
    frame; a rigid motion commutes with arc-length resampling)."""
    qc = scene_cfg.crosswalk_points
    outlines, distance = [], []
    for polygon in polygons:
        ring = scenario_arrays.dedupe(np.concatenate([polygon, polygon[:1]]))
        if len(ring) < 2:
            continue
        xy, heading = scene_features.resample(ring - origin, qc)
        outlines.append(np.concatenate([xy, heading[:, None]], axis=1))
        distance.append(_min_distance(xy + origin, driven).min())
    keep, cut = _keep_nearest(np.asarray(distance), cfg.map_radius_m, cfg.max_crosswalks)
    chosen = np.stack([outlines[k] for k in keep]) if len(keep) else np.zeros((0, qc, 3))
    valid = np.ones(chosen.shape[:2], bool)
    return {"crosswalks": _pad(chosen.astype(np.float32), cfg.max_crosswalks),
            "crosswalks_valid": _pad(valid, cfg.max_crosswalks)}, cut


# ------------------------------------------------------------------------ reference paths


def _world_paths(prep, tracks, ego: int, t0: int, pose: np.ndarray, origin: np.ndarray,
                 route: list[int], cfg: WorldConfig, scene_cfg: SceneConfig,
                 planner_cfg: PlannerConfig) -> paths.ReferencePaths:
    """Reference paths at t0 in the world frame, as cut_sample builds them in the ego frame
    (same lanes, successors, route and obstacles) but ranked route first (paths.py
    `route_first`: the path along the route's lanes leads), then extended along the lanes
    (route lanes first) to cfg.path_samples samples."""
    lanes = prep.lanes
    lines = [p - origin for p in lanes.polylines]
    nearest = (np.minimum.reduceat(np.linalg.norm(lanes.points - origin - pose[:2], axis=1),
                                   lanes.starts) if lines else np.zeros((0,)))
    keep = np.flatnonzero(nearest <= scene_features.PATH_LANE_RADIUS_M)
    index = {int(k): i for i, k in enumerate(keep)}
    successors = [[index[j] for j in lanes.successors[k] if j in index] for k in keep]
    route_local = [index[k] for k in route if k in index] or None
    obstacles = scene_features.obstacles(tracks, ego, t0, scene_features.EgoFrame(origin=origin, yaw=0.0))
    long_cfg = dataclasses.replace(scene_cfg, path_samples=cfg.path_samples)
    ref = paths.build_paths_from_polylines(
        [lines[k] for k in keep], successors, route_local, pose, obstacles,
        scene_cfg=long_cfg, planner_cfg=planner_cfg, route_lanes=route_local,
        route_first=True)
    spacing = float(planner_cfg.path_spacing)
    out_paths, out_valid = np.zeros_like(ref.paths), np.zeros_like(ref.valid)
    for p in range(ref.paths.shape[0]):
        xy = ref.paths[p, ref.valid[p], :2].astype(np.float64)
        if len(xy) == 0:
            continue
        xy = _extend_path(xy, lines, lanes.successors, set(route), cfg.path_samples, spacing)
        yaw, kappa = heading_and_curvature(xy, spacing)
        out_paths[p, : len(xy)] = np.concatenate([xy, yaw[:, None], kappa[:, None]], axis=1)
        out_valid[p, : len(xy)] = True
    return ref.replace(paths=out_paths, valid=out_valid,
                       length_m=(out_valid.sum(axis=1) - 1).clip(0) * np.float32(spacing))


def _extend_path(xy: np.ndarray, lines: list[np.ndarray], successors: list[list[int]],
                 route: set[int], total: int, spacing: float) -> np.ndarray:
    """Continue a path (M, 2) along the lane under its end (a route lane when one is there)
    and that lane's successors (route first, then the straightest) to `total` samples; as far
    as the lanes go."""
    if len(xy) >= total or len(xy) < 2:
        return xy[:total]
    end = xy[-1]
    tail = end - xy[max(len(xy) - 11, 0)]
    found = _lane_under(end, np.arctan2(tail[1], tail[0]), lines, preferred=route)
    if found is None:
        return xy
    lane, segment = found
    pieces = [end[None], lines[lane][segment + 1:]]
    need = (total - len(xy) + 1) * spacing + SMOOTHING_WINDOW_M
    reach = float(np.linalg.norm(lines[lane][-1] - end))
    visited = {lane}
    while reach < need:
        options = [j for j in successors[lane] if j not in visited and len(lines[j]) >= 2]
        if not options:
            break
        options = [j for j in options if j in route] or options
        lane = min(options, key=lambda j: abs(_turn(lines[lane], lines[j])))
        visited.add(lane)
        pieces.append(lines[lane])
        reach += float(np.sum(np.linalg.norm(np.diff(lines[lane], axis=0), axis=1)))
    more = smoothed_lane(np.concatenate(pieces), spacing)  # starts at `end`
    return np.concatenate([xy, more[1: total - len(xy) + 1]])


def _turn(line: np.ndarray, following: np.ndarray) -> float:
    """Heading change (rad) from the end of `line` to the start of `following`."""
    a, b = line[-1] - line[-2], following[1] - following[0]
    return float(wrap_angle(np.arctan2(b[1], b[0]) - np.arctan2(a[1], a[0])))


def _lane_under(point: np.ndarray, heading: float, lines: list[np.ndarray], *,
                preferred: set[int] = frozenset()) -> tuple[int, int] | None:
    """(lane, segment) of the nearest lane segment within EXTEND_MATCH_DISTANCE_M of a
    point (2,) running within EXTEND_MATCH_HEADING_RAD of `heading`, among the `preferred`
    lanes when one of them qualifies (overlapping connectors: stay on the route); None when
    none does."""
    if preferred:
        found = _lane_under(point, heading, [line if k in preferred else line[:0]
                                             for k, line in enumerate(lines)])
        if found is not None:
            return found
    best, best_distance = None, EXTEND_MATCH_DISTANCE_M
    for k, line in enumerate(lines):
        if len(line) < 2 or np.min(np.abs(line - point).max(axis=1)) > 50.0:
            continue
        start, delta = line[:-1], np.diff(line, axis=0)
        t = np.clip(np.sum((point - start) * delta, 1) / np.sum(delta ** 2, 1), 0.0, 1.0)
        distance = np.linalg.norm(start + t[:, None] * delta - point, axis=1)
        aligned = np.abs(wrap_angle(np.arctan2(delta[:, 1], delta[:, 0]) - heading))
        distance = np.where(aligned <= EXTEND_MATCH_HEADING_RAD, distance, np.inf)
        j = int(np.argmin(distance))
        if distance[j] <= best_distance:
            best, best_distance = (k, j), distance[j]
    return best


def _expert_route(ego_log: np.ndarray, ego_valid: np.ndarray, t0_index: int,
                  cfg: WorldConfig) -> tuple[np.ndarray, np.ndarray, int]:
    """(R, 2) expert route: the logged rear axle from t0 (points closer than the spacing
    merged), ROUTE_BACK_M behind and ROUTE_AHEAD_M past it, every route_spacing_m; (R,)
    mask; and the number of points cut by cfg.route_points."""
    rows = np.flatnonzero(ego_valid & (np.arange(len(ego_valid)) >= t0_index))
    xy, yaw = ego_log[rows, :2].astype(np.float64), ego_log[rows, 2].astype(np.float64)
    kept = [xy[0]]
    for point in xy[1:]:
        if np.linalg.norm(point - kept[-1]) >= cfg.route_spacing_m:
            kept.append(point)
    back = xy[0] - ROUTE_BACK_M * np.array([np.cos(yaw[0]), np.sin(yaw[0])])
    ahead = kept[-1] + ROUTE_AHEAD_M * np.array([np.cos(yaw[-1]), np.sin(yaw[-1])])
    line = resample_polyline(np.stack([back, *kept, ahead]), cfg.route_spacing_m)
    cut = max(0, len(line) - cfg.route_points)
    line = line[: cfg.route_points]
    valid = np.arange(cfg.route_points) < len(line)
    return _pad(line.astype(np.float32), cfg.route_points), valid, cut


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

"""A closed-loop world from one ScenarioNet scenario: `sim_scenario_from_scenarionet` (the
selection rules and the frame: dtpp_jax.sim.world's module docstring).

Host side, numpy; metres, radians, m/s.
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from dtpp_jax.config import PlannerConfig, SceneConfig
from dtpp_jax.config_sim import VehicleConfig, WorldConfig
from dtpp_jax.data import scenario_arrays, scenario_format, scene_features
from dtpp_jax.data import scenarionet as sn
from dtpp_jax.geometry import vectors_to_frame, wrap_angle
from dtpp_jax.sim import drivable_map
from dtpp_jax.sim.world import NO_LANE, SimScenario
from dtpp_jax.sim.world_paths import expert_route, route_following_paths, world_reference_paths

MIN_EGO_BOX_M = 0.5  # a recorded ego box smaller than this in length or width is not used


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
    ref = world_reference_paths(prep, tracks, ego, t0, pose, origin, route_lanes, cfg, scene_cfg,
                                planner_cfg)
    ref = route_following_paths(ref, driven - origin, tolerance_m=cfg.route_path_tolerance_m,
                                check_m=cfg.route_path_check_m,
                                spacing=float(planner_cfg.path_spacing))
    route, route_valid, route_cut = expert_route(ego_part["ego_log"], ego_part["ego_valid"],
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
    out["lane_lights"][..., scenario_arrays.UNKNOWN_LIGHT] = True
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
        light = np.where(inside, lanes.light_at[k, idx], scenario_arrays.UNKNOWN_LIGHT)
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

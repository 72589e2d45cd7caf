"""ScenarioNet scenarios (Waymo, nuScenes `.pkl`) -> Samples (Scene + GroundTruth).

A scenario is read with the safe unpickler, checked and normalised once (`load_scenario`):
every array float64, `valid` a (T,) bool mask, box sizes (T,), geometry given as lists wrapped
into arrays, and values at invalid steps zeroed so NaN never travels on. `scenario_samples` then
cuts fixed-shape samples for any ego track and any current step t0, in the ego frame at t0 with
the layouts of dtpp_jax.scene (REFERENCE.md section 1):

- Ego: the recorded self-driving car (metadata `sdc_id`) unless `ego_id` is given;
  `all_vehicles=True` adds every vehicle valid from t0 to the end of the future window that moves
  more than 2 m in it. ScenarioNet positions are box centres; the ego frame (and the ego's own
  past and future) use the rear axle, `rear_axle_offset_m` (1.461 m, nuPlan's vehicle) behind
  the centre along the heading. Velocities are the recorded centre velocities.
- History: 21 steps (2 s) ending at t0; shorter logs give what exists, masked in
  `agents_past_valid`. Steps where a track is unobserved (or before the log starts) hold the
  nearest later observed state (the reference's rule); the ego history, which has no mask, is
  front-filled the same way with its earliest observed state. Ego velocity and acceleration
  are body-frame values at each step; agent velocities are rotated into the ego frame at t0;
  accelerations and yaw rates are one-sided finite differences between observed steps.
- Future: 80 steps (8 s) after t0; `ego_future_valid` / `agents_future_valid` mask steps that
  are unobserved or beyond the log (zeros there).
- Agents: the 20 tracks (vehicles, pedestrians, cyclists) nearest to the ego at t0 among those
  observed at t0, ordered by distance.
- Lanes: drivable centre lines (not bike lanes) with a point within 80 m, sorted by minimum
  point distance, the first 40; each is cut to the run of its points within 80 m that holds
  its nearest point and resampled to 50 points *by arc length* (the reference resamples by point
  index; arc length keeps the spacing even). Heading = direction of the segment under each
  point. Traffic-light one-hot [green, yellow, red, unknown] from `dynamic_map_states` at t0;
  lanes without a light, and lights not observed at t0, are "unknown", as nuPlan's feature
  builder marks unlit lanes.
- Crosswalks: the 5 nearest polygons within 80 m, their closed outline resampled to 30 points.
- Route: the lanes the ego's recorded *future* drives along (plus their recorded left/right
  neighbours), like nuPlan's route roadblocks. It uses the future: training and offline
  evaluation only. Route lanes (10 x 50) are cut and resampled like lanes.
- Reference paths: dtpp_jax.data.paths.build_paths_from_polylines over the drivable lanes
  within 130 m, with recorded successors (`exit_lanes`/`entry_lanes`) or, where a map has
  none, successors rebuilt from geometry (dtpp_jax.data.connectivity); the route lanes are the
  start candidates; obstacles are the stationary (< 0.5 m/s) vehicles and the cones/barriers
  observed at t0.
- Speed limit: the route lane under the ego at t0 (`speed_limit_kmh` / `speed_limit_mph`, Waymo
  only: nuScenes files carry a placeholder 100 km/h), else planner_cfg.default_speed_limit.
"""
from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from dtpp_jax.config import PlannerConfig, SceneConfig
from dtpp_jax.data import connectivity, paths, safe_pickle
from dtpp_jax.data.nuplan import DataFormatError
from dtpp_jax.geometry import vectors_to_frame, wrap_angle
from dtpp_jax.scene import GroundTruth, Sample, Scene

REAR_AXLE_OFFSET_M = 1.461  # nuPlan vehicle: rear axle to box centre
MAP_RADIUS_M = 80.0
# Lanes handed to the path builder: a path reaches 120 m of arc length (so its lanes come
# within 120 m of the ego) from a start lane within a few metres.
PATH_LANE_RADIUS_M = 130.0
MIN_MOTION_M = 2.0  # all_vehicles: a vehicle must move more than this in its window
ROUTE_MATCH_DISTANCE_M = 2.0  # ego centre to lane centre line
ROUTE_MATCH_HEADING_RAD = np.pi / 4
STATIC_SPEED_MPS = 0.5  # agents slower than this are obstacles for the path cost
AGENT_TYPES = ("VEHICLE", "PEDESTRIAN", "CYCLIST")  # one-hot order of AGENT_PAST_COLUMNS
STATIC_OBJECT_TYPES = ("TRAFFIC_CONE", "TRAFFIC_BARRIER")  # obstacles, never agents
_STATIC_KIND, _OTHER_KIND = -2, -1
DRIVABLE_LANE_TYPES = ("LANE_SURFACE_STREET", "LANE_FREEWAY", "LANE_UNKNOWN")
CROSSWALK_TYPE = "CROSSWALK"
_TRAFFIC_LIGHT_COLUMN = {  # -> index in [green, yellow, red, unknown]
    "LANE_STATE_GO": 0, "LANE_STATE_ARROW_GO": 0,
    "LANE_STATE_CAUTION": 1, "LANE_STATE_ARROW_CAUTION": 1, "LANE_STATE_FLASHING_CAUTION": 1,
    "LANE_STATE_STOP": 2, "LANE_STATE_ARROW_STOP": 2, "LANE_STATE_FLASHING_STOP": 2,
}
_UNKNOWN_LIGHT = 3
_TRACK_KEYS = ("position", "heading", "velocity", "valid", "length", "width")
MPH = 0.44704  # m/s
KMH = 1.0 / 3.6  # m/s


class ScenarioFormatError(DataFormatError):
    """A ScenarioNet file that breaks the layout; the message names the file and the key."""


# ----------------------------------------------------------------------------- loading


def load_scenario(path: str | os.PathLike) -> dict:
    """Read and check one ScenarioNet `.pkl` without running code from it.

    Returns the normalised scenario dict (see `normalise_scenario`). Raises ScenarioFormatError
    (a ValueError) naming the file and the key for missing or malformed content, and
    safe_pickle.UnsafePickleError / CorruptPickleError for unsafe or unreadable pickles.
    """
    source = os.fspath(path)
    return normalise_scenario(safe_pickle.load(source), source=source)


def normalise_scenario(raw: Any, *, source: str = "scenario") -> dict:
    """Check a ScenarioNet dict and return a normalised copy.

    Track states become float64 position (T, 2), heading (T,), velocity (T, 2), length and
    width (T,), and valid (T,) bool, with zeros at invalid steps; lane polylines and crosswalk
    polygons become float64 (N, 2). Idempotent. Raises ScenarioFormatError naming `source`,
    the key and the expected shape; NaN/Inf at a valid step is an error.
    """
    if not isinstance(raw, Mapping):
        raise ScenarioFormatError(f"{source}: top level is {type(raw).__name__}, expected dict")
    for key in ("length", "tracks", "map_features"):
        if key not in raw:
            raise ScenarioFormatError(f"{source}: missing key {key!r}")
    steps = raw["length"]
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ScenarioFormatError(f"{source}: key 'length' is {steps!r}, expected int >= 1")
    steps = int(steps)
    for key in ("tracks", "map_features"):
        if not isinstance(raw[key], Mapping):
            raise ScenarioFormatError(f"{source}: key {key!r} is {type(raw[key]).__name__}, "
                                      f"expected dict")
    metadata = raw.get("metadata") or {}
    if not isinstance(metadata, Mapping):
        raise ScenarioFormatError(f"{source}: key 'metadata' is not a dict")
    out = dict(raw)
    out["length"] = steps
    out["metadata"] = dict(metadata)
    out["tracks"] = {str(tid): _normalise_track(track, steps, f"{source}: tracks[{tid!r}]")
                     for tid, track in raw["tracks"].items()}
    out["map_features"] = {str(fid): _normalise_feature(feat, f"{source}: map_features[{fid!r}]")
                           for fid, feat in raw["map_features"].items()}
    out["dynamic_map_states"] = _check_lights(raw.get("dynamic_map_states") or {}, steps, source)
    _check_timestamps(out["metadata"], steps, source)
    return out


def _normalise_track(track: Any, steps: int, where: str) -> dict:
    if not isinstance(track, Mapping) or "state" not in track or "type" not in track:
        raise ScenarioFormatError(f"{where}: expected a dict with 'type' and 'state'")
    state = track["state"]
    if not isinstance(state, Mapping):
        raise ScenarioFormatError(f"{where}: 'state' is not a dict")
    for key in _TRACK_KEYS:
        if key not in state:
            raise ScenarioFormatError(f"{where}: state is missing key {key!r}")
    valid = _array(state["valid"], f"{where}.state['valid']", (steps,), squeeze=True)
    if not np.all((valid == 0) | (valid == 1)):
        raise ScenarioFormatError(f"{where}.state['valid']: values other than 0/1")
    valid = valid.astype(bool)
    fields = {
        "position": _array(state["position"], f"{where}.state['position']", (steps, None)),
        "heading": _array(state["heading"], f"{where}.state['heading']", (steps,), squeeze=True),
        "velocity": _array(state["velocity"], f"{where}.state['velocity']", (steps, 2)),
        "length": _array(state["length"], f"{where}.state['length']", (steps,), squeeze=True),
        "width": _array(state["width"], f"{where}.state['width']", (steps,), squeeze=True),
    }
    if fields["position"].shape[1] < 2:
        raise ScenarioFormatError(f"{where}.state['position'] has shape "
                                  f"{fields['position'].shape}, expected (T={steps}, 2 or 3)")
    fields["position"] = fields["position"][:, :2]
    clean = {}
    for key, value in fields.items():
        mask = valid.reshape((steps,) + (1,) * (value.ndim - 1))
        if not np.all(np.isfinite(value) | ~mask):
            raise ScenarioFormatError(f"{where}.state[{key!r}] has NaN/Inf at a valid step")
        clean[key] = np.where(mask & np.isfinite(value), value, 0.0)
    clean["valid"] = valid
    return {"type": str(track["type"]), "state": clean, "metadata": track.get("metadata", {})}


def _normalise_feature(feature: Any, where: str) -> dict:
    if not isinstance(feature, Mapping) or "type" not in feature:
        raise ScenarioFormatError(f"{where}: expected a dict with 'type'")
    out = dict(feature)
    kind = str(feature["type"])
    out["type"] = kind
    geometry = "polyline" if kind.startswith("LANE_") else (
        "polygon" if kind == CROSSWALK_TYPE else None)
    if geometry is not None:
        if geometry not in feature:
            raise ScenarioFormatError(f"{where}: {kind} is missing key {geometry!r}")
        points = _array(feature[geometry], f"{where}[{geometry!r}]", (None, None))
        if points.shape[0] < 1 or points.shape[1] < 2:
            raise ScenarioFormatError(f"{where}[{geometry!r}] has shape {points.shape}, "
                                      f"expected (N >= 1, 2 or 3)")
        if not np.all(np.isfinite(points)):
            raise ScenarioFormatError(f"{where}[{geometry!r}] contains NaN or Inf")
        out[geometry] = points[:, :2]
    return out


def _check_lights(lights: Any, steps: int, source: str) -> dict:
    if not isinstance(lights, Mapping):
        raise ScenarioFormatError(f"{source}: key 'dynamic_map_states' is not a dict")
    out = {}
    for key, light in lights.items():
        where = f"{source}: dynamic_map_states[{key!r}]"
        state = light.get("state") if isinstance(light, Mapping) else None
        states = state.get("object_state") if isinstance(state, Mapping) else None
        if not isinstance(states, (list, tuple)) or len(states) != steps:
            raise ScenarioFormatError(f"{where}: state['object_state'] must be a list of "
                                      f"T={steps} str|None")
        stop = light.get("stop_point")
        if stop is not None:
            stop = _array(stop, f"{where}['stop_point']", (None,))
            if stop.shape[0] < 2 or not np.all(np.isfinite(stop)):
                raise ScenarioFormatError(f"{where}['stop_point'] must be 2-3 finite numbers")
        out[str(key)] = {**light, "stop_point": stop}
    return out


def _check_timestamps(metadata: dict, steps: int, source: str) -> None:
    ts = metadata.get("ts")
    if ts is None:
        return
    ts = _array(ts, f"{source}: metadata['ts']", (steps,), squeeze=True)
    if steps > 1 and not np.all(np.isfinite(ts)):
        raise ScenarioFormatError(f"{source}: metadata['ts'] contains NaN or Inf")
    metadata["ts"] = ts


def _array(value: Any, where: str, shape: tuple[int | None, ...], squeeze: bool = False
           ) -> np.ndarray:
    """float64 array of `shape` (None = any); (T, 1) is squeezed to (T,) when asked."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ScenarioFormatError(f"{where}: not numeric ({err})") from err
    if squeeze and arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    wanted = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        raise ScenarioFormatError(f"{where} has shape {arr.shape}, expected {wanted}")
    return arr


# ----------------------------------------------------------------------- prepared arrays


@dataclasses.dataclass(frozen=True)
class Window:
    """One sample to cut: the ego track and the current step index t0."""

    ego_id: str
    t0: int


@dataclasses.dataclass(frozen=True)
class _Tracks:
    """All tracks stacked. N tracks, T steps; world frame, float64."""

    ids: list[str]
    kinds: np.ndarray  # (N,) int: index into AGENT_TYPES, _STATIC_KIND, _OTHER_KIND
    xy: np.ndarray  # (N, T, 2) box centre, m
    heading: np.ndarray  # (N, T) rad, as recorded
    velocity: np.ndarray  # (N, T, 2) m/s, world frame
    accel: np.ndarray  # (N, T, 2) m/s^2, world frame
    yaw_rate: np.ndarray  # (N, T) rad/s
    size: np.ndarray  # (N, T, 2) length, width, m
    valid: np.ndarray  # (N, T) bool


@dataclasses.dataclass(frozen=True)
class _Lanes:
    """Drivable lanes of the map. L lanes; points of all lanes concatenated (world frame)."""

    ids: list[str]
    polylines: list[np.ndarray]  # L x (N_i, 2), consecutive duplicates removed
    points: np.ndarray  # (sum N_i, 2)
    point_heading: np.ndarray  # (sum N_i,) rad, direction of the segment leaving each point
    owner: np.ndarray  # (sum N_i,) lane index of each point
    starts: np.ndarray  # (L,) offset of each lane in `points`
    successors: list[list[int]]
    neighbours: list[list[int]]  # recorded left/right neighbours (empty when unknown)
    speed_limit: np.ndarray  # (L,) m/s, nan when unknown
    light_at: np.ndarray  # (L, T) int column of the traffic-light one-hot
    recorded_connectivity: bool


@dataclasses.dataclass(frozen=True)
class PreparedScenario:
    """A normalised scenario with its tracks and map stacked for fast sample cutting."""

    source: str
    scenario_id: str
    steps: int
    sdc_id: str | None
    current_index: int | None
    tracks: _Tracks
    lanes: _Lanes
    crosswalks: list[np.ndarray]  # C x (N_i, 2) outlines, world frame
    # The normalised map features (feature id -> dict), for geometry read on demand (lane
    # widths, road edges: dtpp_jax.sim.drivable_map).
    map_features: Mapping = dataclasses.field(default_factory=dict, repr=False)


def prepare_scenario(scenario: Mapping, *, source: str = "scenario",
                     lane_types: tuple[str, ...] = DRIVABLE_LANE_TYPES) -> PreparedScenario:
    """Normalise (if needed) and stack a scenario once; reuse it for all its samples.

    lane_types: map feature types used as lanes (map lanes, route, paths); bike lanes are left
    out by default (not drivable, and nuPlan's lane layers have none).
    """
    sd = normalise_scenario(scenario, source=source)
    meta = sd["metadata"]
    sdc = meta.get("sdc_id")
    current = meta.get("current_time_index")
    return PreparedScenario(
        source=source, scenario_id=str(sd.get("id", meta.get("scenario_id", ""))),
        steps=sd["length"], sdc_id=None if sdc is None else str(sdc),
        current_index=None if current is None else int(current),
        tracks=_stack_tracks(sd["tracks"], sd["length"], _time_step(meta)),
        lanes=_stack_lanes(sd, lane_types, ignore_speed_limits=meta.get("dataset") == "nuscenes"),
        crosswalks=[f["polygon"] for f in sd["map_features"].values()
                    if f["type"] == CROSSWALK_TYPE],
        map_features=sd["map_features"])


def _time_step(meta: Mapping) -> float:
    ts = meta.get("ts")
    if ts is not None and len(ts) > 1:
        return float(np.median(np.diff(ts)))
    return float(meta.get("sample_rate") or 0.1)


def _stack_tracks(tracks: Mapping, steps: int, dt: float) -> _Tracks:
    ids = list(tracks)

    def state(key: str) -> np.ndarray:  # (N, T, ...) stacked over tracks
        if ids:
            return np.stack([tracks[i]["state"][key] for i in ids])
        return np.zeros((0, steps) + ((2,) if key in ("position", "velocity") else ()))

    valid = state("valid").astype(bool)
    velocity, heading = state("velocity"), state("heading")
    return _Tracks(
        ids=ids,
        kinds=np.array([_kind(tracks[i]["type"]) for i in ids], dtype=int),
        xy=state("position"), heading=heading, velocity=velocity,
        accel=_observed_rate(velocity, valid, dt),
        yaw_rate=_observed_rate(heading, valid, dt, angular=True),
        size=np.stack([state("length"), state("width")], axis=-1), valid=valid)


def _kind(track_type: str) -> int:
    if track_type in AGENT_TYPES:
        return AGENT_TYPES.index(track_type)
    return _STATIC_KIND if track_type in STATIC_OBJECT_TYPES else _OTHER_KIND


def _observed_rate(value: np.ndarray, valid: np.ndarray, dt: float,
                   angular: bool = False) -> np.ndarray:
    """d value / dt per step (N, T, ...): backward difference where the previous step is
    observed, else forward, else 0."""
    diff = value[:, 1:] - value[:, :-1]
    if angular:
        diff = wrap_angle(diff)
    pair = valid[:, 1:] & valid[:, :-1]
    pair = pair.reshape(pair.shape + (1,) * (value.ndim - 2))
    rate = np.where(pair, diff / dt, 0.0)
    zero = np.zeros_like(rate[:, :1])
    backward = np.concatenate([zero, rate], axis=1)
    forward = np.concatenate([rate, zero], axis=1)
    has_back = np.concatenate([np.zeros_like(pair[:, :1]), pair], axis=1)
    return np.where(has_back, backward, forward)


def _stack_lanes(sd: Mapping, lane_types: tuple[str, ...], *, ignore_speed_limits: bool
                 ) -> _Lanes:
    feats = sd["map_features"]
    ids = [fid for fid, f in feats.items() if f["type"] in lane_types]
    polylines = [_dedupe(feats[i]["polyline"]) for i in ids]
    counts = np.array([len(p) for p in polylines], dtype=int)
    successors, recorded = connectivity.lane_successors(ids, [feats[i] for i in ids], polylines)
    index = {lane: k for k, lane in enumerate(ids)}
    neighbours = [[index[str(n["feature_id"])] for side in ("left_neighbor", "right_neighbor")
                   for n in (feats[i].get(side) or [])
                   if isinstance(n, Mapping) and str(n.get("feature_id")) in index] for i in ids]
    limits = np.array([np.nan if ignore_speed_limits else _speed_limit(feats[i]) for i in ids])
    return _Lanes(
        ids=ids, polylines=polylines,
        points=np.concatenate(polylines) if polylines else np.zeros((0, 2)),
        point_heading=np.concatenate([_segment_headings(p) for p in polylines])
        if polylines else np.zeros((0,)),
        owner=np.repeat(np.arange(len(ids)), counts),
        starts=np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(int),
        successors=successors, neighbours=neighbours, speed_limit=limits,
        light_at=_lights_per_lane(sd["dynamic_map_states"], ids, polylines, sd["length"]),
        recorded_connectivity=recorded)


def dedupe_mask(polyline: np.ndarray) -> np.ndarray:
    """(N,) bool: the points of polyline (N, >=2) kept when consecutive repeats are dropped."""
    return np.concatenate([[True], np.linalg.norm(np.diff(polyline, axis=0), axis=1) > 1e-6])


def _dedupe(polyline: np.ndarray) -> np.ndarray:
    """Drop consecutive repeated points (they carry no direction)."""
    return polyline[dedupe_mask(polyline)]


def _segment_headings(polyline: np.ndarray) -> np.ndarray:
    """(N,) heading of the segment leaving each point; the last point repeats the previous."""
    if len(polyline) < 2:
        return np.zeros(len(polyline))
    d = np.diff(polyline, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([heading, heading[-1:]])


def _speed_limit(feature: Mapping) -> float:
    for key, unit in (("speed_limit_kmh", KMH), ("speed_limit_mph", MPH)):
        value = feature.get(key)
        if isinstance(value, (int, float, np.floating)) and np.isfinite(value) and value > 0:
            return float(value) * unit
    return np.nan


def _lights_per_lane(lights: Mapping, ids: list[str], polylines: list[np.ndarray],
                     steps: int) -> np.ndarray:
    """(L, T) one-hot column per lane and step. A light names its lane; when that id is not a
    lane of this map (converted files keyed by list position), the light goes to the one lane
    starting at its stop point (within 0.5 m), if exactly one does."""
    table = np.full((len(ids), steps), _UNKNOWN_LIGHT, dtype=np.int8)
    index = {lane: k for k, lane in enumerate(ids)}
    starts = np.stack([p[0] for p in polylines]) if polylines else np.zeros((0, 2))
    for key, light in lights.items():
        lane = index.get(str(light.get("lane", key)))
        if lane is None and light.get("stop_point") is not None and len(starts):
            near = np.flatnonzero(np.linalg.norm(starts - light["stop_point"][:2], axis=1) < 0.5)
            lane = int(near[0]) if len(near) == 1 else None
        if lane is not None:
            table[lane] = [_TRAFFIC_LIGHT_COLUMN.get(s, _UNKNOWN_LIGHT)
                           for s in light["state"]["object_state"]]
    return table


# ---------------------------------------------------------------------------- windows


def sample_windows(prep: PreparedScenario, *, scene_cfg: SceneConfig = SceneConfig(),
                   ego_id: str | None = None, start_index: int | None = None,
                   all_vehicles: bool = False, stride: int = 10,
                   min_future_steps: int | None = None) -> tuple[list[Window], str]:
    """Which (ego, t0) samples a scenario gives, and why none when the list is empty.

    t0: `start_index` when given, else every `stride` steps from `current_time_index`
    (Waymo) or the first step with a full history (H - 1), up to the last step that still has
    `min_future_steps` (default: all future_steps) recorded steps after it.
    Egos: `ego_id`, else the SDC; with `all_vehicles`, also each vehicle observed at t0 and at
    every future step of the window that moves > 2 m in it. Every ego must be observed at t0.
    """
    need = scene_cfg.future_steps if min_future_steps is None else int(min_future_steps)
    if start_index is not None:
        times = [int(start_index)] if 0 <= start_index < prep.steps - need else []
    else:
        first = prep.current_index if prep.current_index is not None else \
            scene_cfg.history_steps - 1
        times = list(range(first, prep.steps - need, max(int(stride), 1)))
    if not times:
        return [], (f"no current step with {need} future steps: the log has {prep.steps} steps"
                    + (f", start_index={start_index}" if start_index is not None else ""))
    tracks = prep.tracks
    index = {tid: k for k, tid in enumerate(tracks.ids)}
    named = ego_id if ego_id is not None else prep.sdc_id
    if ego_id is not None and ego_id not in index:
        raise KeyError(f"{prep.source}: ego_id {ego_id!r} is not a track of this scenario")
    windows = []
    for t0 in times:
        egos = [named] if named in index and tracks.valid[index[named], t0] else []
        if all_vehicles:
            egos += [tid for tid in _moving_vehicles(tracks, t0, scene_cfg.future_steps)
                     if tid not in egos]
        windows += [Window(tid, t0) for tid in egos]
    if windows:
        return windows, ""
    movers = "; no vehicle observed through a window moves > 2 m" if all_vehicles else ""
    if named is None:
        return [], "no sdc_id in the metadata" + (movers or " (pass ego_id or all_vehicles=True)")
    return [], f"ego {named!r} not observed at any current step {times}{movers}"


def _moving_vehicles(tracks: _Tracks, t0: int, future_steps: int) -> list[str]:
    end = t0 + future_steps + 1
    if end > tracks.valid.shape[1]:
        return []
    window = slice(t0, end)
    observed = np.all(tracks.valid[:, window], axis=1) & (tracks.kinds == 0)
    travel = np.linalg.norm(tracks.xy[:, window] - tracks.xy[:, t0:t0 + 1], axis=-1).max(axis=1)
    return [tracks.ids[k] for k in np.flatnonzero(observed & (travel > MIN_MOTION_M))]


# ------------------------------------------------------------------------------ cutting


def scenario_samples(scenario: Mapping | PreparedScenario, *, ego_id: str | None = None,
                     start_index: int | None = None, scene_cfg: SceneConfig = SceneConfig(),
                     planner_cfg: PlannerConfig = PlannerConfig(), all_vehicles: bool = False,
                     stride: int = 10, stride_s: float | None = None,
                     min_future_steps: int | None = None, build_paths: bool = True,
                     rear_axle_offset_m: float = REAR_AXLE_OFFSET_M,
                     source: str = "scenario") -> list[Sample]:
    """Cut validated Samples from one scenario (see the module docstring for every rule).

    Args: see `sample_windows` for ego_id, start_index, all_vehicles, stride (steps) and
      min_future_steps; stride_s: the stride in seconds instead (wins when given);
      build_paths: build reference paths (else all paths invalid).
    Returns: list of Samples, shapes from scene_cfg (ego frame at t0, float32).
    """
    prep = scenario if isinstance(scenario, PreparedScenario) else prepare_scenario(
        scenario, source=source)
    windows, _ = sample_windows(prep, scene_cfg=scene_cfg, ego_id=ego_id,
                                start_index=start_index, all_vehicles=all_vehicles,
                                stride=_stride_steps(stride, stride_s, scene_cfg),
                                min_future_steps=min_future_steps)
    return [cut_sample(prep, w, scene_cfg=scene_cfg, planner_cfg=planner_cfg,
                       build_paths=build_paths, rear_axle_offset_m=rear_axle_offset_m)
            for w in windows]


def _stride_steps(stride: int, stride_s: float | None, cfg: SceneConfig) -> int:
    if stride_s is None:
        return int(stride)
    if not stride_s > 0:
        raise ValueError(f"stride_s must be > 0 seconds, got {stride_s}")
    return max(int(round(stride_s / cfg.dt)), 1)


@dataclasses.dataclass(frozen=True)
class _Frame:
    """The ego frame at t0: world point p -> R(-yaw) (p - origin)."""

    origin: np.ndarray  # (2,) world, rear axle
    yaw: float

    def points(self, xy: np.ndarray) -> np.ndarray:
        return vectors_to_frame(np.asarray(xy) - self.origin, self.yaw)

    def vectors(self, v: np.ndarray) -> np.ndarray:
        return vectors_to_frame(np.asarray(v), self.yaw)

    def headings(self, heading: np.ndarray) -> np.ndarray:
        return wrap_angle(np.asarray(heading) - self.yaw)


def cut_sample(prep: PreparedScenario, window: Window, *, scene_cfg: SceneConfig = SceneConfig(),
               planner_cfg: PlannerConfig = PlannerConfig(), build_paths: bool = True,
               rear_axle_offset_m: float = REAR_AXLE_OFFSET_M) -> Sample:
    """One Sample for `window` (ego track, t0), validated against scene_cfg."""
    tracks, t0 = prep.tracks, window.t0
    ego = tracks.ids.index(window.ego_id)
    if not tracks.valid[ego, t0]:
        raise ValueError(f"{prep.source}: ego {window.ego_id!r} is not observed at step {t0}")
    rear = _rear_axle(tracks.xy[ego], tracks.heading[ego], rear_axle_offset_m)  # (T, 2)
    frame = _Frame(origin=rear[t0], yaw=float(tracks.heading[ego, t0]))
    hist = np.arange(t0 - scene_cfg.history_steps + 1, t0 + 1)
    fut = np.arange(t0 + 1, t0 + 1 + scene_cfg.future_steps)
    agents = _nearest_agents(tracks, ego, t0, frame, scene_cfg.num_agents)
    agents_past, agents_past_valid = _agent_history(tracks, agents, hist, frame, scene_cfg)
    agents_future, agents_future_valid = _future(tracks.xy, tracks.heading, tracks.valid,
                                                 agents, fut, frame)
    ego_future, ego_future_valid = _future(rear[None], tracks.heading[ego][None],
                                           tracks.valid[ego][None], np.zeros(1, int), fut, frame)
    route = _route_lanes(prep.lanes, tracks, ego, t0, fut)
    local = _LocalLanes.of(prep.lanes, frame)
    lanes, lanes_valid = _lane_features(local, t0, scene_cfg.num_lanes, scene_cfg.lane_points)
    route_feat, route_valid = _lane_features(local, t0, scene_cfg.num_route_lanes,
                                             scene_cfg.route_points, subset=route)
    crosswalks, crosswalks_valid = _crosswalk_features(prep.crosswalks, frame, scene_cfg)
    limit = prep.lanes.speed_limit[route[0]] if route else np.nan
    scene = Scene(
        ego_past=_ego_history(tracks, ego, rear, hist, frame),
        agents_past=agents_past, agents_past_valid=agents_past_valid,
        agents_valid=np.arange(scene_cfg.num_agents) < len(agents),
        lanes=lanes, lanes_valid=lanes_valid,
        crosswalks=crosswalks, crosswalks_valid=crosswalks_valid,
        route_lanes=route_feat[..., :3], route_lanes_valid=route_valid,
        paths=np.zeros((scene_cfg.num_paths, scene_cfg.path_samples, 4), np.float32),
        paths_valid=np.zeros((scene_cfg.num_paths, scene_cfg.path_samples), bool),
        speed_limit=np.float32(limit if np.isfinite(limit) else planner_cfg.default_speed_limit))
    if build_paths:
        scene = _with_paths(scene, local, tracks, ego, t0, route, frame, scene_cfg,
                            planner_cfg)
    truth = GroundTruth(ego_future=ego_future[0], ego_future_valid=ego_future_valid[0],
                        agents_future=_pad(agents_future, scene_cfg.num_agents),
                        agents_future_valid=_pad(agents_future_valid, scene_cfg.num_agents))
    return Sample(scene=scene, truth=truth).validate(
        scene_cfg, source=f"{prep.source} (ego {window.ego_id}, t0={t0})")


def _rear_axle(xy: np.ndarray, heading: np.ndarray, offset: float) -> np.ndarray:
    return xy - offset * np.stack([np.cos(heading), np.sin(heading)], -1)


def _fill_index(steps: np.ndarray, valid_row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For steps (K,) (possibly outside the log): observed mask (K,), and the index of the
    nearest observed step at or after each (requires the last step observed)."""
    inside = (steps >= 0) & (steps < valid_row.shape[0])
    observed = inside & valid_row[np.clip(steps, 0, valid_row.shape[0] - 1)]
    position = np.where(observed, np.arange(len(steps)), len(steps) - 1)
    later = np.minimum.accumulate(position[::-1])[::-1]
    return observed, steps[later]


def _ego_history(tracks: _Tracks, ego: int, rear: np.ndarray, hist: np.ndarray,
                 frame: _Frame) -> np.ndarray:
    """(H, 7): x, y, heading in the ego frame; vx, vy, ax, ay in the body frame of each step."""
    _, idx = _fill_index(hist, tracks.valid[ego])
    heading = tracks.heading[ego, idx]
    body_v = vectors_to_frame(tracks.velocity[ego, idx], heading)
    body_a = vectors_to_frame(tracks.accel[ego, idx], heading)
    return np.concatenate([frame.points(rear[idx]), frame.headings(heading)[:, None],
                           body_v, body_a], axis=1).astype(np.float32)


def _nearest_agents(tracks: _Tracks, ego: int, t0: int, frame: _Frame, count: int
                    ) -> np.ndarray:
    candidates = np.flatnonzero(tracks.valid[:, t0] & (tracks.kinds >= 0))
    candidates = candidates[candidates != ego]
    distance = np.linalg.norm(frame.points(tracks.xy[candidates, t0]), axis=-1)
    return candidates[np.argsort(distance, kind="stable")[:count]]


def _agent_history(tracks: _Tracks, agents: np.ndarray, hist: np.ndarray, frame: _Frame,
                   cfg: SceneConfig) -> tuple[np.ndarray, np.ndarray]:
    """(A, H, 11) AGENT_PAST_COLUMNS and (A, H) observed mask; padding rows are zero."""
    past = np.zeros((cfg.num_agents, cfg.history_steps, 11), np.float32)
    valid = np.zeros((cfg.num_agents, cfg.history_steps), bool)
    for row, k in enumerate(agents):
        observed, idx = _fill_index(hist, tracks.valid[k])
        one_hot = np.zeros((len(idx), 3))
        one_hot[:, tracks.kinds[k]] = 1.0
        past[row] = np.concatenate([
            frame.points(tracks.xy[k, idx]), frame.headings(tracks.heading[k, idx])[:, None],
            frame.vectors(tracks.velocity[k, idx]), tracks.yaw_rate[k, idx][:, None],
            tracks.size[k, idx], one_hot], axis=1)
        valid[row] = observed
    return past, valid


def _future(xy: np.ndarray, heading: np.ndarray, valid: np.ndarray, rows: np.ndarray,
            fut: np.ndarray, frame: _Frame) -> tuple[np.ndarray, np.ndarray]:
    """(n, F, 3) x, y, heading in the ego frame and (n, F) mask (zeros beyond the log)."""
    inside = fut < xy.shape[1]
    idx = np.where(inside, fut, 0)
    mask = valid[rows][:, idx] & inside[None]
    poses = np.concatenate([frame.points(xy[rows][:, idx]),
                            frame.headings(heading[rows][:, idx])[..., None]], axis=-1)
    return np.where(mask[..., None], poses, 0.0).astype(np.float32), mask


def _pad(x: np.ndarray, count: int) -> np.ndarray:
    out = np.zeros((count,) + x.shape[1:], x.dtype)
    out[: len(x)] = x
    return out


# --------------------------------------------------------------------------------- map


@dataclasses.dataclass(frozen=True)
class _LocalLanes:
    """The lanes of one sample in its ego frame (computed once per sample)."""

    lanes: _Lanes
    points: np.ndarray  # (sum N_i, 2) ego frame
    distance: np.ndarray  # (sum N_i,) m from the ego
    nearest: np.ndarray  # (L,) m, each lane's nearest point

    @classmethod
    def of(cls, lanes: _Lanes, frame: _Frame) -> "_LocalLanes":
        points = frame.points(lanes.points)
        distance = np.sqrt(np.sum(points ** 2, axis=1))
        nearest = (np.minimum.reduceat(distance, lanes.starts) if len(lanes.ids)
                   else np.zeros((0,)))
        return cls(lanes=lanes, points=points, distance=distance, nearest=nearest)

    def line(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Lane k's points (N_k, 2) and their distances (N_k,)."""
        part = slice(self.lanes.starts[k], self.lanes.starts[k] + len(self.lanes.polylines[k]))
        return self.points[part], self.distance[part]


def _lane_features(local: _LocalLanes, t0: int, count: int, num_points: int,
                   subset: list[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(count, Q, 7) LANE_COLUMNS and (count, Q) mask: the nearest lanes (of `subset`, default
    all) within MAP_RADIUS_M, each cut to its run of points inside the radius that holds its
    nearest point and resampled by arc length."""
    out = np.zeros((count, num_points, 7), np.float32)
    valid = np.zeros((count, num_points), bool)
    near = local.nearest <= MAP_RADIUS_M
    if subset is not None:
        chosen = np.zeros_like(near)
        chosen[subset] = True
        near &= chosen
    candidates = np.flatnonzero(near)
    row = 0
    for k in candidates[np.argsort(local.nearest[candidates], kind="stable")]:
        if row == count:
            break
        points, distance = local.line(k)
        run = _run_inside(distance)
        if run.stop - run.start < 2:
            continue  # one point inside the radius: no direction
        xy, heading = _resample(points[run], num_points)
        out[row, :, :2], out[row, :, 2] = xy, heading
        out[row, :, 3 + local.lanes.light_at[k, t0]] = 1.0
        valid[row] = True
        row += 1
    return out, valid


def _run_inside(distance: np.ndarray) -> slice:
    """The run of consecutive points (of one lane's distances (N,)) within MAP_RADIUS_M that
    holds the lane's nearest point."""
    inside = distance <= MAP_RADIUS_M
    centre = int(np.argmin(distance))
    if not inside[centre]:
        return slice(0, 0)
    return _expand(inside, centre)


def _expand(inside: np.ndarray, centre: int) -> slice:
    """The run of True in `inside` (N,) around index `centre`."""
    outside = np.flatnonzero(~inside)
    before, after = outside[outside < centre], outside[outside > centre]
    return slice(int(before[-1]) + 1 if len(before) else 0,
                 int(after[0]) if len(after) else len(inside))


def _resample(xy: np.ndarray, num_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Points (N >= 2, 2) -> (Q, 2) evenly spaced by arc length, ends kept, and the heading
    (Q,) of the segment under each sample."""
    seg = np.diff(xy, axis=0)
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
    targets = np.linspace(0.0, along[-1], num_points)
    points = np.stack([np.interp(targets, along, xy[:, 0]),
                       np.interp(targets, along, xy[:, 1])], axis=-1)
    under = np.clip(np.searchsorted(along, targets, side="right") - 1, 0, len(seg) - 1)
    return points, wrap_angle(np.arctan2(seg[under, 1], seg[under, 0]))


def _crosswalk_features(polygons: list[np.ndarray], frame: _Frame, cfg: SceneConfig
                        ) -> tuple[np.ndarray, np.ndarray]:
    """(C, Q, 3) x, y, heading of the nearest crosswalk outlines within MAP_RADIUS_M."""
    out = np.zeros((cfg.num_crosswalks, cfg.crosswalk_points, 3), np.float32)
    valid = np.zeros((cfg.num_crosswalks, cfg.crosswalk_points), bool)
    outlines = []
    for polygon in polygons:
        ring = _dedupe(np.concatenate([polygon, polygon[:1]]))
        if len(ring) < 2:
            continue
        xy, heading = _resample(frame.points(ring), cfg.crosswalk_points)
        distance = float(np.min(np.linalg.norm(xy, axis=1)))
        if distance <= MAP_RADIUS_M:
            outlines.append((distance, xy, heading))
    outlines.sort(key=lambda item: item[0])
    for row, (_, xy, heading) in enumerate(outlines[: cfg.num_crosswalks]):
        out[row, :, :2], out[row, :, 2] = xy, heading
        valid[row] = True
    return out, valid


def _route_lanes(lanes: _Lanes, tracks: _Tracks, ego: int, t0: int, fut: np.ndarray
                 ) -> list[int]:
    """Lanes the ego drives along from t0 to the end of its recorded future, in order, then
    their recorded neighbours. Each observed step is matched to the nearest lane point within
    ROUTE_MATCH_DISTANCE_M whose heading is within ROUTE_MATCH_HEADING_RAD of the ego's."""
    steps = np.concatenate([[t0], fut[fut < tracks.valid.shape[1]]])
    steps = steps[tracks.valid[ego, steps]]
    if len(lanes.ids) == 0 or len(steps) == 0:
        return []
    xy, heading = tracks.xy[ego, steps], tracks.heading[ego, steps]
    low, high = xy.min(axis=0) - ROUTE_MATCH_DISTANCE_M, xy.max(axis=0) + ROUTE_MATCH_DISTANCE_M
    near = np.flatnonzero(np.all((lanes.points >= low) & (lanes.points <= high), axis=1))
    if len(near) == 0:
        return []
    gap = np.linalg.norm(xy[:, None, :] - lanes.points[near][None], axis=-1)  # (K, M)
    turn = np.abs(wrap_angle(lanes.point_heading[near][None] - heading[:, None]))
    gap = np.where((gap <= ROUTE_MATCH_DISTANCE_M) & (turn <= ROUTE_MATCH_HEADING_RAD), gap,
                   np.inf)
    best = np.argmin(gap, axis=1)
    matched = np.isfinite(gap[np.arange(len(steps)), best])
    visited = list(dict.fromkeys(int(lanes.owner[near[b]]) for b in best[matched]))
    extra = [n for lane in visited for n in lanes.neighbours[lane]]
    return list(dict.fromkeys(visited + extra))


def _with_paths(scene: Scene, local: _LocalLanes, tracks: _Tracks, ego: int, t0: int,
                route: list[int], frame: _Frame, scene_cfg: SceneConfig,
                planner_cfg: PlannerConfig) -> Scene:
    """Scene with reference paths from the lanes within PATH_LANE_RADIUS_M (ego frame)."""
    keep = np.flatnonzero(local.nearest <= PATH_LANE_RADIUS_M)
    index = {int(k): i for i, k in enumerate(keep)}
    polylines = [local.line(k)[0] for k in keep]
    successors = [[index[j] for j in local.lanes.successors[k] if j in index] for k in keep]
    route_local = [index[k] for k in route if k in index] or None
    ref = paths.build_paths_from_polylines(
        polylines, successors, route_local, np.zeros(3), _obstacles(tracks, ego, t0, frame),
        scene_cfg=scene_cfg, planner_cfg=planner_cfg, route_lanes=route_local)
    return scene.replace(paths=ref.paths, paths_valid=ref.valid)


def _obstacles(tracks: _Tracks, ego: int, t0: int, frame: _Frame) -> np.ndarray:
    """(n, 2) ego-frame centres at t0 of stationary vehicles and of cones / barriers."""
    speed = np.linalg.norm(tracks.velocity[:, t0], axis=-1)
    still = ((tracks.kinds == 0) & (speed < STATIC_SPEED_MPS)) | (tracks.kinds == _STATIC_KIND)
    still &= tracks.valid[:, t0]
    still[ego] = False
    return frame.points(tracks.xy[still, t0]).reshape(-1, 2)


# --------------------------------------------------------------------------- directory


@dataclasses.dataclass
class ScenarioNetReport:
    """What a directory read produced.

    kept: files that gave samples; empty: (file, reason) for readable files without a sample
    window; skipped: (file, reason) for unreadable / unsafe / malformed files;
    samples: (file, ego id, t0) per sample, in order; seconds: wall clock of the read.
    """

    kept: int = 0
    empty: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    skipped: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    samples: list[tuple[str, str, int]] = dataclasses.field(default_factory=list)
    seconds: float = 0.0

    def summary(self) -> str:
        lines = [f"{len(self.samples)} sample(s) from {self.kept} file(s); "
                 f"{len(self.empty)} without samples, {len(self.skipped)} skipped; "
                 f"{self.seconds:.1f} s"]
        lines += [f"  no samples {name}: {reason}" for name, reason in self.empty]
        lines += [f"  skipped {name}: {reason}" for name, reason in self.skipped]
        return "\n".join(lines)


def load_scenarionet_dir(directory: str | os.PathLike, *, scene_cfg: SceneConfig = SceneConfig(),
                         planner_cfg: PlannerConfig = PlannerConfig(),
                         all_vehicles: bool = False, stride: int = 10,
                         stride_s: float | None = None, min_future_steps: int | None = None,
                         build_paths: bool = True, verbose: bool = False
                         ) -> tuple[list[Sample], ScenarioNetReport]:
    """Samples of every `*.pkl` under `directory` (recursively, sorted).

    A file that is unsafe, unreadable or breaks the layout (or gives a sample that fails
    Sample.validate) is skipped and reported with its reason; the other arguments are those
    of `scenario_samples`.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: not a directory of ScenarioNet .pkl files")
    began = time.perf_counter()
    samples: list[Sample] = []
    report = ScenarioNetReport()
    for file in sorted(directory.rglob("*.pkl")):
        try:
            prep = prepare_scenario(load_scenario(file), source=str(file))
            windows, reason = sample_windows(
                prep, scene_cfg=scene_cfg, all_vehicles=all_vehicles,
                stride=_stride_steps(stride, stride_s, scene_cfg),
                min_future_steps=min_future_steps)
            cut = [cut_sample(prep, w, scene_cfg=scene_cfg, planner_cfg=planner_cfg,
                              build_paths=build_paths) for w in windows]
        except ValueError as err:  # format, unsafe and corrupt pickle errors, failed validation
            report.skipped.append((str(file), str(err)))
            continue
        except (TypeError, KeyError, IndexError, AttributeError) as err:
            # Untrusted content of an unexpected kind deep inside (e.g. a number for a list).
            report.skipped.append((str(file), f"unexpected content ({type(err).__name__}: "
                                              f"{err})"))
            continue
        if not cut:
            report.empty.append((str(file), reason))
            continue
        samples += cut
        report.kept += 1
        report.samples += [(str(file), w.ego_id, w.t0) for w in windows]
    report.seconds = time.perf_counter() - began
    if verbose:
        print(report.summary())
    return samples, report

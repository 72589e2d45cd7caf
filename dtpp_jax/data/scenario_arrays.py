"""A normalised scenario's tracks and lanes stacked into arrays (host side, numpy), once per
scenario, for fast sample cutting (dtpp_jax.data.scenarionet.prepare_scenario).

World frame, float64; metres, radians, m/s.
"""
from __future__ import annotations

import dataclasses
from typing import Mapping

import numpy as np

from dtpp_jax.data import connectivity
from dtpp_jax.geometry import wrap_angle

AGENT_TYPES = ("VEHICLE", "PEDESTRIAN", "CYCLIST")  # one-hot order of AGENT_PAST_COLUMNS
STATIC_OBJECT_TYPES = ("TRAFFIC_CONE", "TRAFFIC_BARRIER")  # obstacles, never agents
STATIC_KIND, OTHER_KIND = -2, -1
_TRAFFIC_LIGHT_COLUMN = {  # -> index in [green, yellow, red, unknown]
    "LANE_STATE_GO": 0, "LANE_STATE_ARROW_GO": 0,
    "LANE_STATE_CAUTION": 1, "LANE_STATE_ARROW_CAUTION": 1, "LANE_STATE_FLASHING_CAUTION": 1,
    "LANE_STATE_STOP": 2, "LANE_STATE_ARROW_STOP": 2, "LANE_STATE_FLASHING_STOP": 2,
}
UNKNOWN_LIGHT = 3  # column of "unknown" in [green, yellow, red, unknown]
MPH = 0.44704  # m/s
KMH = 1.0 / 3.6  # m/s


@dataclasses.dataclass(frozen=True)
class Tracks:
    """All tracks stacked. N tracks, T steps; world frame, float64."""

    ids: list[str]
    kinds: np.ndarray  # (N,) int: index into AGENT_TYPES, STATIC_KIND, OTHER_KIND
    xy: np.ndarray  # (N, T, 2) box centre, m
    heading: np.ndarray  # (N, T) rad, as recorded
    velocity: np.ndarray  # (N, T, 2) m/s, world frame
    accel: np.ndarray  # (N, T, 2) m/s^2, world frame
    yaw_rate: np.ndarray  # (N, T) rad/s
    size: np.ndarray  # (N, T, 2) length, width, m
    valid: np.ndarray  # (N, T) bool


@dataclasses.dataclass(frozen=True)
class Lanes:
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


def time_step(meta: Mapping) -> float:
    ts = meta.get("ts")
    if ts is not None and len(ts) > 1:
        return float(np.median(np.diff(ts)))
    return float(meta.get("sample_rate") or 0.1)


def stack_tracks(tracks: Mapping, steps: int, dt: float) -> Tracks:
    ids = list(tracks)

    def state(key: str) -> np.ndarray:  # (N, T, ...) stacked over tracks
        if ids:
            return np.stack([tracks[i]["state"][key] for i in ids])
        return np.zeros((0, steps) + ((2,) if key in ("position", "velocity") else ()))

    valid = state("valid").astype(bool)
    velocity, heading = state("velocity"), state("heading")
    return Tracks(
        ids=ids,
        kinds=np.array([_kind(tracks[i]["type"]) for i in ids], dtype=int),
        xy=state("position"), heading=heading, velocity=velocity,
        accel=_observed_rate(velocity, valid, dt),
        yaw_rate=_observed_rate(heading, valid, dt, angular=True),
        size=length_first(np.stack([state("length"), state("width")], axis=-1)), valid=valid)


def length_first(size: np.ndarray) -> np.ndarray:
    """Boxes (N, T, 2) as (length, width) with length >= width (m). ScenarioNet's nuScenes
    converter writes the recorded ego's length and width swapped (4.08 m wide, 1.73 m long);
    no road user is wider than long."""
    return np.sort(size, axis=-1)[..., ::-1]


def _kind(track_type: str) -> int:
    if track_type in AGENT_TYPES:
        return AGENT_TYPES.index(track_type)
    return STATIC_KIND if track_type in STATIC_OBJECT_TYPES else OTHER_KIND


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


def stack_lanes(sd: Mapping, lane_types: tuple[str, ...], *, ignore_speed_limits: bool
                ) -> Lanes:
    feats = sd["map_features"]
    ids = [fid for fid, f in feats.items() if f["type"] in lane_types]
    polylines = [dedupe(feats[i]["polyline"]) for i in ids]
    counts = np.array([len(p) for p in polylines], dtype=int)
    successors, recorded = connectivity.lane_successors(ids, [feats[i] for i in ids], polylines)
    index = {lane: k for k, lane in enumerate(ids)}
    neighbours = [[index[str(n["feature_id"])] for side in ("left_neighbor", "right_neighbor")
                   for n in (feats[i].get(side) or [])
                   if isinstance(n, Mapping) and str(n.get("feature_id")) in index] for i in ids]
    limits = np.array([np.nan if ignore_speed_limits else _speed_limit(feats[i]) for i in ids])
    return Lanes(
        ids=ids, polylines=polylines,
        points=np.concatenate(polylines) if polylines else np.zeros((0, 2)),
        point_heading=np.concatenate([segment_headings(p) for p in polylines])
        if polylines else np.zeros((0,)),
        owner=np.repeat(np.arange(len(ids)), counts),
        starts=np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(int),
        successors=successors, neighbours=neighbours, speed_limit=limits,
        light_at=_lights_per_lane(sd["dynamic_map_states"], ids, polylines, sd["length"]),
        recorded_connectivity=recorded)


def dedupe_mask(polyline: np.ndarray) -> np.ndarray:
    """(N,) bool: the points of polyline (N, >=2) kept when consecutive repeats are dropped."""
    return np.concatenate([[True], np.linalg.norm(np.diff(polyline, axis=0), axis=1) > 1e-6])


def dedupe(polyline: np.ndarray) -> np.ndarray:
    """Drop consecutive repeated points (they carry no direction)."""
    return polyline[dedupe_mask(polyline)]


def segment_headings(polyline: np.ndarray) -> np.ndarray:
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
    table = np.full((len(ids), steps), UNKNOWN_LIGHT, dtype=np.int8)
    index = {lane: k for k, lane in enumerate(ids)}
    starts = np.stack([p[0] for p in polylines]) if polylines else np.zeros((0, 2))
    for key, light in lights.items():
        lane = index.get(str(light.get("lane", key)))
        if lane is None and light.get("stop_point") is not None and len(starts):
            near = np.flatnonzero(np.linalg.norm(starts - light["stop_point"][:2], axis=1) < 0.5)
            lane = int(near[0]) if len(near) == 1 else None
        if lane is not None:
            table[lane] = [_TRAFFIC_LIGHT_COLUMN.get(s, UNKNOWN_LIGHT)
                           for s in light["state"]["object_state"]]
    return table



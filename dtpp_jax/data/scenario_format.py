"""The normalised scenario dict that every scenario reader returns (ScenarioNet pickles,
CommonRoad XML, Argoverse 2): `normalise_scenario` checks a raw dict once and returns every
array float64, `valid` a (T,) bool mask, box sizes (T,), geometry wrapped into arrays, and
values at invalid steps zeroed so NaN never travels on.

Positions are box centres (m, world frame), headings in rad, velocities in m/s.
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from dtpp_jax.data.nuplan import DataFormatError

REAR_AXLE_OFFSET_M = 1.461  # nuPlan vehicle: rear axle to box centre
DRIVABLE_LANE_TYPES = ("LANE_SURFACE_STREET", "LANE_FREEWAY", "LANE_UNKNOWN")
CROSSWALK_TYPE = "CROSSWALK"
_TRACK_KEYS = ("position", "heading", "velocity", "valid", "length", "width")


class ScenarioFormatError(DataFormatError):
    """A ScenarioNet file that breaks the layout; the message names the file and the key."""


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



"""Argoverse 2 logs (forecasting scenarios; sensor / scenario-mining cuboid logs) ->
ScenarioNet dicts.

    scenario = load_scenario("argoverse2/sensor/<log id>")   # or a forecasting folder

Feather / Parquet are read with pyarrow (the optional extra `av2`), the map JSON with the
standard library. The `av2` package itself is not used: it requires torch, opencv, kornia,
numba and polars, far too heavy for a reader of three tables. Conventions of the result
(the layout of /work/shared/data/MANIFEST.md, normalised as scenario_format.normalise_scenario
returns it; city frame, m, s, rad):

- Forecasting (`scenario_<id>.parquet`): the 110 steps at 10 Hz; position, heading, velocity
  as recorded; the file has no box sizes, so every track gets its type's NOMINAL_SIZES.
  `current_time_index` = 49, the last observed step.
- Sensor and scenario-mining logs (`annotations.feather` / `annotations_with_ego.feather`,
  `city_SE3_egovehicle.feather`): one step per lidar sweep (the annotation time stamps,
  about 10 Hz; `metadata['ts']` holds the real times). Each cuboid pose (ego frame of its
  sweep) is composed with the ego pose nearest in time (the shared logs hold a pose at every
  sweep): city = R_ego (R_box, t_box) + t_ego; heading = yaw of the composed rotation;
  velocity = finite differences of the city centres over the real times (central between
  observed neighbours, else one-sided). The scenario-mining EGO_VEHICLE cuboid only gives
  the ego's size.
- The recorded ego is the SDC: track `AV` (forecasting) or `ego` (poses). Its pose origin
  is the rear axle (Argoverse 2's ego-vehicle frame), so its track position is moved
  scenario_format.REAR_AXLE_OFFSET_M forward along the heading to the box centre; the planner's
  rear axle then is Argoverse 2's ego origin.
- Types (CATEGORY_TYPES): vehicles -> VEHICLE, pedestrians -> PEDESTRIAN, (motor)cyclists,
  bicycles, motorcycles, wheeled devices -> CYCLIST, cones -> TRAFFIC_CONE, barrels and
  bollards -> TRAFFIC_BARRIER, else OTHER.
- Map: lane segments are lanes (id = segment id; VEHICLE / BUS -> LANE_SURFACE_STREET,
  BIKE -> LANE_BIKE_LANE); the centre line is the file's `centerline` or the midpoints of
  the boundaries (dtpp_jax.data.boundaries); `width` (N, 2) = distances from each centre
  point to the left / right boundary; successors / predecessors -> `exit_lanes` /
  `entry_lanes`; neighbours pointing the same way -> `left_neighbor` / `right_neighbor`.
  Drivable-area outlines (closed) are ROAD_EDGE_BOUNDARY polylines; pedestrian crossings
  (edge1, edge2) are CROSSWALK polygons. No speed limits, no traffic lights.
- `metadata['recording_id']` = the log / scenario id (the split key).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from dtpp_jax.data import boundaries
from dtpp_jax.data.scenario_format import REAR_AXLE_OFFSET_M, ScenarioFormatError, normalise_scenario
from dtpp_jax.geometry import wrap_angle

EGO_SIZE = (4.877, 2.0)  # m, the scenario-mining EGO_VEHICLE cuboid's length, width
NOMINAL_SIZES = {"VEHICLE": (4.7, 2.0), "PEDESTRIAN": (0.7, 0.7), "CYCLIST": (2.0, 0.7),
                 "OTHER": (1.0, 1.0)}  # m, forecasting tracks (the file has no sizes)
BUS_SIZE = (12.0, 2.6)
FORECAST_TYPES = {"vehicle": "VEHICLE", "bus": "VEHICLE", "pedestrian": "PEDESTRIAN",
                  "cyclist": "CYCLIST", "motorcyclist": "CYCLIST"}
CATEGORY_TYPES = {
    **{c: "VEHICLE" for c in ("REGULAR_VEHICLE", "LARGE_VEHICLE", "BUS", "BOX_TRUCK", "TRUCK",
                              "TRUCK_CAB", "VEHICULAR_TRAILER", "SCHOOL_BUS", "ARTICULATED_BUS",
                              "MESSAGE_BOARD_TRAILER", "RAILED_VEHICLE")},
    **{c: "PEDESTRIAN" for c in ("PEDESTRIAN", "OFFICIAL_SIGNALER", "STROLLER", "WHEELCHAIR")},
    **{c: "CYCLIST" for c in ("BICYCLIST", "MOTORCYCLIST", "BICYCLE", "MOTORCYCLE",
                              "WHEELED_DEVICE", "WHEELED_RIDER")},
    "CONSTRUCTION_CONE": "TRAFFIC_CONE", "CONSTRUCTION_BARREL": "TRAFFIC_BARRIER",
    "BOLLARD": "TRAFFIC_BARRIER"}
LANE_TYPES = {"VEHICLE": "LANE_SURFACE_STREET", "BUS": "LANE_SURFACE_STREET",
              "BIKE": "LANE_BIKE_LANE"}
CURRENT_INDEX = 49  # forecasting: 50 observed steps
POSE_COLUMNS = ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
FORECAST_COLUMNS = ("track_id", "object_type", "timestep", "position_x", "position_y",
                    "heading", "velocity_x", "velocity_y", "num_timestamps")
ANNOTATION_FILES = ("annotations.feather", "annotations_with_ego.feather")


class Argoverse2FormatError(ScenarioFormatError):
    """An Argoverse 2 file that cannot be read; the message names the file and the column."""


def find_inputs(directory: str | os.PathLike) -> list[Path]:
    """The log folders under `directory` (recursively), sorted: folders with a
    `scenario_*.parquet`, or with annotations and `city_SE3_egovehicle.feather`."""
    folder = Path(directory)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: not a directory of Argoverse 2 logs")
    found = {p.parent for p in folder.rglob("scenario_*.parquet")}
    found |= {p.parent for name in ANNOTATION_FILES for p in folder.rglob(name)
              if (p.parent / "city_SE3_egovehicle.feather").exists()}
    return sorted(found)


def load_scenario(path: str | os.PathLike) -> dict:
    """One Argoverse 2 log folder (or its scenario parquet) as a normalised ScenarioNet dict.

    Raises Argoverse2FormatError (a ValueError) naming the file and the column / element for
    missing columns, non-finite values or a missing map; ImportError without pyarrow.
    """
    folder = Path(path)
    folder = folder.parent if folder.is_file() else folder
    parquet = sorted(folder.glob("scenario_*.parquet"))
    if parquet:
        tracks, steps, ts, sdc, log_id, extra = _forecast_tracks(parquet[0])
    else:
        tracks, steps, ts, sdc, log_id, extra = _sensor_tracks(folder)
    features = _map_features(_map_file(folder))
    scenario = {
        "id": log_id, "version": "argoverse2", "length": steps, "tracks": tracks,
        "dynamic_map_states": {}, "map_features": features,
        "metadata": {"dataset": "argoverse2", "scenario_id": log_id, "id": log_id, "ts": ts,
                     "sdc_id": sdc, "coordinate": "right-handed", "metadrive_processed": False,
                     "source_file": str(folder), "recording_id": log_id,
                     "sample_rate": 0.1, "track_length": steps, **extra}}
    return normalise_scenario(scenario, source=str(folder))


# ----------------------------------------------------------------------------- tables


def _table(path: Path, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    try:
        from pyarrow import feather, parquet
    except ImportError as err:
        raise ImportError("reading Argoverse 2 needs pyarrow: pip install 'dtpp-jax[av2]'"
                          ) from err
    if not path.exists():
        raise Argoverse2FormatError(f"{path}: file not found")
    try:
        table = (parquet.read_table(path) if path.suffix == ".parquet"
                 else feather.read_table(path))
    except Exception as err:  # pyarrow raises its own error kinds for corrupt files
        raise Argoverse2FormatError(f"{path}: unreadable ({type(err).__name__}: {err})"
                                    ) from None
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise Argoverse2FormatError(f"{path}: missing column(s) {missing}")
    out = {c: np.asarray(table.column(c).to_numpy(zero_copy_only=False)) for c in columns}
    for column, values in out.items():
        if values.dtype.kind == "f" and not np.all(np.isfinite(values)):
            row = int(np.flatnonzero(~np.isfinite(values))[0])
            raise Argoverse2FormatError(f"{path}: column {column!r} row {row} is not finite")
    return out


def _forecast_tracks(path: Path):
    t = _table(path, FORECAST_COLUMNS)
    steps = int(t["num_timestamps"][0]) if len(t["num_timestamps"]) else 0
    if steps < 1 or np.any(t["timestep"] < 0) or np.any(t["timestep"] >= steps):
        raise Argoverse2FormatError(f"{path}: column 'timestep' outside [0, num_timestamps="
                                    f"{steps})")
    tracks = {}
    for track_id in dict.fromkeys(t["track_id"].tolist()):
        rows = np.flatnonzero(t["track_id"] == track_id)
        step = t["timestep"][rows]
        kind = "VEHICLE" if track_id == "AV" else FORECAST_TYPES.get(
            str(t["object_type"][rows[0]]), "OTHER")
        size = EGO_SIZE if track_id == "AV" else (
            BUS_SIZE if t["object_type"][rows[0]] == "bus" else NOMINAL_SIZES[kind])
        xy = np.zeros((steps, 2))
        velocity = np.zeros((steps, 2))
        heading = np.zeros(steps)
        xy[step] = np.stack([t["position_x"][rows], t["position_y"][rows]], axis=1)
        velocity[step] = np.stack([t["velocity_x"][rows], t["velocity_y"][rows]], axis=1)
        heading[step] = t["heading"][rows]
        valid = np.zeros(steps, bool)
        valid[step] = True
        if track_id == "AV":
            xy = _rear_axle_to_centre(xy, heading)
        tracks[str(track_id)] = _track(kind, str(t["object_type"][rows[0]]), str(track_id), xy,
                                       heading, velocity, size, valid)
    return (tracks, steps, 0.1 * np.arange(steps), "AV", path.stem.removeprefix("scenario_"),
            {"current_time_index": CURRENT_INDEX})


def _sensor_tracks(folder: Path):
    names = [folder / n for n in ANNOTATION_FILES if (folder / n).exists()]
    if not names:
        raise Argoverse2FormatError(f"{folder}: no {' or '.join(ANNOTATION_FILES)} and no "
                                    f"scenario_*.parquet")
    boxes = _table(names[0], ("timestamp_ns", "track_uuid", "category", "length_m", "width_m")
                   + POSE_COLUMNS)
    poses = _table(folder / "city_SE3_egovehicle.feather", ("timestamp_ns",) + POSE_COLUMNS)
    frames = np.unique(boxes["timestamp_ns"])
    if len(frames) == 0 or len(poses["timestamp_ns"]) == 0:
        raise Argoverse2FormatError(f"{names[0]}: no annotated sweeps or no ego poses")
    seconds = (frames - frames[0]) * 1e-9
    ego_r, ego_t = _nearest_poses(poses, frames)  # (F, 3, 3), (F, 3)
    frame_of = np.searchsorted(frames, boxes["timestamp_ns"])
    tracks, ego_size = {}, EGO_SIZE
    for uuid in dict.fromkeys(boxes["track_uuid"].tolist()):
        rows = np.flatnonzero(boxes["track_uuid"] == uuid)
        category = str(boxes["category"][rows[0]])
        if category == "EGO_VEHICLE":
            ego_size = (float(boxes["length_m"][rows[0]]), float(boxes["width_m"][rows[0]]))
            continue
        f = frame_of[rows]
        rotation = np.einsum("fij,fjk->fik", ego_r[f], _rotations(boxes, rows))
        centre = np.einsum("fij,fj->fi", ego_r[f], _column_stack(boxes, rows, POSE_COLUMNS[4:]))
        centre += ego_t[f]
        xy, heading, valid = (np.zeros((len(frames), 2)), np.zeros(len(frames)),
                              np.zeros(len(frames), bool))
        xy[f], heading[f], valid[f] = centre[:, :2], _yaw(rotation), True
        size = (float(np.median(boxes["length_m"][rows])), float(np.median(boxes["width_m"][rows])))
        tracks[str(uuid)] = _track(CATEGORY_TYPES.get(category, "OTHER"), category, str(uuid),
                                   xy, heading, _finite_velocity(xy, valid, seconds), size, valid)
    ego_heading = _yaw(ego_r)
    ego_xy = _rear_axle_to_centre(ego_t[:, :2], ego_heading)
    everywhere = np.ones(len(frames), bool)
    tracks["ego"] = _track("VEHICLE", "EGO_VEHICLE", "ego", ego_xy, ego_heading,
                           _finite_velocity(ego_xy, everywhere, seconds), ego_size, everywhere)
    return tracks, len(frames), seconds, "ego", folder.name, {"timestamps_ns": frames}


def _column_stack(table: dict, rows: np.ndarray, columns) -> np.ndarray:
    return np.stack([table[c][rows].astype(np.float64) for c in columns], axis=1)


def _rotations(table: dict, rows: np.ndarray) -> np.ndarray:
    """(K, 3, 3) rotation matrices of the unit quaternions (qw, qx, qy, qz) of `rows`."""
    w, x, y, z = _column_stack(table, rows, POSE_COLUMNS[:4]).T
    norm = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], 1)


def _nearest_poses(poses: dict, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ego rotation (F, 3, 3) and translation (F, 3) at the pose nearest each frame time."""
    order = np.argsort(poses["timestamp_ns"])
    stamps = poses["timestamp_ns"][order]
    right = np.clip(np.searchsorted(stamps, frames), 1, len(stamps) - 1) if len(stamps) > 1 \
        else np.zeros(len(frames), int)
    left = np.maximum(right - 1, 0)
    nearest = np.where(np.abs(stamps[left] - frames) <= np.abs(stamps[right] - frames),
                       left, right)
    rows = order[nearest]
    return _rotations(poses, rows), _column_stack(poses, rows, POSE_COLUMNS[4:])


def _yaw(rotation: np.ndarray) -> np.ndarray:
    return np.arctan2(rotation[..., 1, 0], rotation[..., 0, 0])


def _rear_axle_to_centre(xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
    return xy + REAR_AXLE_OFFSET_M * np.stack([np.cos(heading), np.sin(heading)], axis=-1)


def _finite_velocity(xy: np.ndarray, valid: np.ndarray, seconds: np.ndarray) -> np.ndarray:
    """(T, 2) m/s: central differences between observed neighbours, else one-sided, else 0."""
    velocity = np.zeros_like(xy)
    before = np.concatenate([[False], valid[:-1] & valid[1:]])  # step t-1 observed with t
    after = np.concatenate([valid[:-1] & valid[1:], [False]])
    prev_i, next_i = np.maximum(np.arange(len(xy)) - 1, 0), np.minimum(np.arange(len(xy)) + 1,
                                                                       len(xy) - 1)
    lo = np.where(before, prev_i, np.arange(len(xy)))
    hi = np.where(after, next_i, np.arange(len(xy)))
    span = seconds[hi] - seconds[lo]
    moved = span > 0
    velocity[moved] = (xy[hi[moved]] - xy[lo[moved]]) / span[moved, None]
    return np.where(valid[:, None], velocity, 0.0)


def _track(kind: str, original: str, track_id: str, xy, heading, velocity, size, valid) -> dict:
    steps = len(valid)
    state = {"position": np.concatenate([np.where(valid[:, None], xy, 0.0),
                                         np.zeros((steps, 1))], axis=1),
             "heading": np.where(valid, wrap_angle(heading), 0.0),
             "velocity": np.where(valid[:, None], velocity, 0.0), "valid": valid,
             "length": np.where(valid, size[0], 0.0), "width": np.where(valid, size[1], 0.0),
             "height": np.zeros(steps)}
    return {"type": kind, "state": state,
            "metadata": {"track_length": steps, "type": original, "object_id": track_id,
                         "original_id": track_id}}


# -------------------------------------------------------------------------------- map


def _map_file(folder: Path) -> Path:
    found = sorted(folder.glob("log_map_archive_*.json")) + \
        sorted(folder.glob("map/log_map_archive_*.json"))
    if not found:
        raise Argoverse2FormatError(f"{folder}: no log_map_archive_*.json (or map/...)")
    return found[0]


def _xy(points, where: str) -> np.ndarray:
    try:
        xy = np.array([[float(p["x"]), float(p["y"])] for p in points], np.float64)
    except (KeyError, TypeError, ValueError) as err:
        raise Argoverse2FormatError(f"{where}: expected a list of {{x, y, z}} points ({err})"
                                    ) from None
    if xy.ndim != 2 or len(xy) < 2 or not np.all(np.isfinite(xy)):
        raise Argoverse2FormatError(f"{where}: expected >= 2 finite points, got {xy.shape}")
    return xy


def _map_features(path: Path) -> dict:
    try:
        archive = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise Argoverse2FormatError(f"{path}: unreadable map JSON ({err})") from None
    segments = archive.get("lane_segments")
    if not isinstance(segments, dict):
        raise Argoverse2FormatError(f"{path}: missing 'lane_segments'")
    features, centres = {}, {}
    for key, seg in segments.items():
        where = f"{path}: lane_segments[{key}]"
        left = _xy(seg.get("left_lane_boundary"), f"{where}['left_lane_boundary']")
        right = _xy(seg.get("right_lane_boundary"), f"{where}['right_lane_boundary']")
        if seg.get("centerline") is not None:
            centre = _xy(seg["centerline"], f"{where}['centerline']")
            width = np.stack([boundaries.distance_to_polyline(centre, left),
                              boundaries.distance_to_polyline(centre, right)], axis=1)
        else:
            centre, width = boundaries.centreline_and_widths(left, right)
        centres[int(seg.get("id", key))] = centre
        features[str(seg.get("id", key))] = {
            "type": LANE_TYPES.get(seg.get("lane_type"), "LANE_UNKNOWN"),
            "polyline": _with_z(centre), "width": width,
            "entry_lanes": [int(i) for i in seg.get("predecessors") or []],
            "exit_lanes": [int(i) for i in seg.get("successors") or []],
            "is_intersection": bool(seg.get("is_intersection", False)), "interpolating": False}
    for key, seg in segments.items():
        feature = features[str(seg.get("id", key))]
        for side in ("left", "right"):
            other = seg.get(f"{side}_neighbor_id")
            same = other is not None and int(other) in centres and _same_direction(
                centres[int(seg.get("id", key))], centres[int(other)])
            feature[f"{side}_neighbor"] = [{"feature_id": int(other)}] if same else []
    for key, area in (archive.get("drivable_areas") or {}).items():
        ring = _xy(area.get("area_boundary"), f"{path}: drivable_areas[{key}]['area_boundary']")
        features[f"drivable_area_{key}"] = {"type": "ROAD_EDGE_BOUNDARY",
                                            "polyline": _with_z(np.concatenate([ring, ring[:1]]))}
    for key, crossing in (archive.get("pedestrian_crossings") or {}).items():
        where = f"{path}: pedestrian_crossings[{key}]"
        edge1, edge2 = _xy(crossing.get("edge1"), f"{where}['edge1']"), \
            _xy(crossing.get("edge2"), f"{where}['edge2']")
        features[f"crosswalk_{key}"] = {"type": "CROSSWALK", "polygon": _with_z(
            np.concatenate([edge1, edge2[::-1]]))}
    return features


def _same_direction(a: np.ndarray, b: np.ndarray) -> bool:
    return float(np.dot(a[-1] - a[0], b[-1] - b[0])) > 0.0


def _with_z(xy: np.ndarray) -> np.ndarray:
    return np.concatenate([xy, np.zeros((len(xy), 1))], axis=1)

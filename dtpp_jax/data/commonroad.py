"""CommonRoad scenarios (NGSIM 2017a/2018a; highD, exiD, SinD 2020a) -> ScenarioNet dicts.

    scenario = load_scenario("USA_US101-4_1_T-1.xml")   # the dict dtpp_jax.data.scenarionet reads

The XML is read by dtpp_jax.data.commonroad_xml (standard library only: commonroad-io cannot
be installed beside orbax-checkpoint, and does not read the 2017a/2018a layouts). Conventions
of the result (the layout of /work/shared/data/MANIFEST.md, normalised as
scenario_format.normalise_scenario returns it):

- Time: one 10 Hz grid (`metadata['ts']` = 0, 0.1, ... s) from the earliest to the latest
  state in the file. File times are seconds (2017a/2018a) or step indices x timeStepSize
  (2020a). Some files declare a timeStepSize that their own states contradict: the reader
  measures the state interval as median(|displacement| / (speed x declared interval)) over
  moving road users, and where that ratio lies within 10 % of an integer k >= 2 it scales
  every file time (and the light cycles) by k. On the shared files: highD k = 2 (states
  0.2 s apart, declared 0.1 s), SinD k = 5 (0.5 s apart: the 6-step yellow phase lasts 3 s),
  NGSIM and exiD k = 1. `metadata['time_scale']`, `time_step_declared_s` and
  `state_interval_s` record it.
- Tracks: states off the 10 Hz grid (exiD's 5 Hz, highD's and SinD's corrected intervals)
  are interpolated between consecutive states by cubic Hermite splines of the position with
  the recorded velocity vectors as tangents (velocity = the spline's derivative; heading
  linear in the unwrapped angle), so positions, velocities and headings stay consistent.
  A track is valid from its first to its last state. Velocity vectors are the recorded speed
  along the heading, or finite differences of the positions where a state has no velocity.
  NGSIM's jittering video-tracked states are first smoothed (STATE_SMOOTHING: a 2 s cubic
  Savitzky-Golay filter of positions and headings, velocity = the smoothed positions'
  derivative); `metadata['state_smoothing']` records the filter (None: as recorded).
  Sizes: rectangle length x width; circles (SinD pedestrians) their diameter. Types: car,
  truck, bus, taxi, priorityVehicle -> VEHICLE; bicycle, motorcycle -> CYCLIST (as
  ScenarioNet's nuScenes converter); pedestrian -> PEDESTRIAN; else OTHER. Drone recordings
  have no self-driving car: `metadata['sdc_id']` is None (every vehicle can be the ego). The
  planning problem's ego (an initial state only) is not a track.
- Lanes: one feature per lanelet, id = the lanelet id. Centre line = midpoints of the paired
  left/right boundary points; `width` (N, 2) = the distances to them; `exit_lanes` /
  `entry_lanes` = successors / predecessors; `left_neighbor` / `right_neighbor` = the adjacent
  lanelets of the same driving direction; `speed_limit_kmh` from <speedLimit> (2017a/2018a)
  or a max-speed traffic sign (2020a, MAX_SPEED_SIGNS). Types: LANE_FREEWAY (laneletType
  interstate / highway / mainCarriageWay / ramps, or a 2018a file tagged `highway`),
  LANE_BIKE_LANE (bicycleLane, or bicycles only), CROSSWALK polygons (crosswalk lanelets, or
  pedestrians only), sidewalks left out, else LANE_SURFACE_STREET.
- Road edges: ROAD_EDGE_BOUNDARY polylines where a drivable lanelet's boundary is the edge of
  the union of all drivable lanelets (dtpp_jax.data.boundaries.outer_edges), so lane strips
  and road corridors together are the lanelet area.
- Traffic lights (SinD): `dynamic_map_states[lanelet id]` for every lanelet with a
  trafficLightRef: per 10 Hz step the cycle's colour at that file step ((step - timeOffset)
  mod cycle length, as CommonRoad defines it): green -> LANE_STATE_GO, yellow ->
  LANE_STATE_CAUTION, red / redYellow -> LANE_STATE_STOP, inactive -> LANE_STATE_UNKNOWN;
  `stop_point` = the lanelet's stop line centre (else its centre line's end).
- `metadata['recording_id']`: the benchmark ID's country and map name without the map
  number (`USA_US101`, `USA_Lanker`, `NGSIM_Peachtree`, `DEU_LocationAUpper26`,
  `DEU_AachenBrand`, `CHN_SIND`): one location. The time windows of one drone recording and
  the NGSIM scenarios cut from the same recordings (which share vehicles across map numbers)
  always share it, so splits by it never split a recording.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from scipy.signal import savgol_filter

from dtpp_jax.data import boundaries
from dtpp_jax.data.commonroad_xml import CommonRoadFormatError, Document, parse
from dtpp_jax.data.scenario_format import DRIVABLE_LANE_TYPES, normalise_scenario
from dtpp_jax.geometry import wrap_angle

GRID_DT = 0.1  # s
# Savitzky-Golay smoothing of the recorded states per data set: (window s, polynomial order).
# NGSIM's video-tracked positions jitter (the 95th percentile of |dv/dt| from consecutive
# positions is about 10 m/s^2 on a Peachtree file, 2 m/s^2 on highD); a 2 s cubic window
# keeps manoeuvres of a second and longer. The other sources are used as recorded.
STATE_SMOOTHING = {"ngsim": (2.0, 3)}
MAX_SPEED_SIGNS = ("274", "R2-1")  # max-speed sign ids (DEU/CHN/ZAM, USA); value in m/s
FREEWAY_TYPES = ("interstate", "highway", "mainCarriageWay", "accessRamp", "exitRamp")
VEHICLE_TYPES = ("car", "truck", "bus", "taxi", "priorityVehicle", "parkedVehicle")
CYCLIST_TYPES = ("bicycle", "motorcycle")
LIGHT_STATES = {"green": "LANE_STATE_GO", "yellow": "LANE_STATE_CAUTION",
                "red": "LANE_STATE_STOP", "redYellow": "LANE_STATE_STOP"}
MIN_MOVING_SPEED = 1.0  # m/s: states used to measure the state interval
DATASETS = (("highd", "highd"), ("exid", "exid"), ("sind", "sind"), ("ngsim", "ngsim"),
            ("ngsim", "us101"), ("ngsim", "lanker"), ("ngsim", "peachtree"))

__all__ = ["CommonRoadFormatError", "find_inputs", "load_scenario", "recording_id"]


def find_inputs(directory: str | os.PathLike) -> list[Path]:
    """The CommonRoad XML files under `directory` (recursively), sorted."""
    folder = Path(directory)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: not a directory of CommonRoad .xml files")
    return sorted(folder.rglob("*.xml"))


def load_scenario(path: str | os.PathLike) -> dict:
    """One CommonRoad XML file as a normalised ScenarioNet dict (module docstring).

    Raises CommonRoadFormatError (a ValueError) naming the file and the element for XML that
    is not well formed, a missing lanelet / light / sign reference or a non-finite value.
    """
    source = os.fspath(path)
    doc = parse(source)
    scale = time_scale(doc)
    interval = _file_interval(doc) * scale
    times = [_file_seconds(doc, o.time) * scale for o in doc.obstacles]
    start = min((t[0] for t in times), default=0.0)
    end = max((t[-1] for t in times), default=0.0)
    steps = int(np.floor((end - start) / GRID_DT + 1e-6)) + 1
    grid = start + GRID_DT * np.arange(steps)
    dataset = dataset_of(doc)
    smoothing = STATE_SMOOTHING.get(dataset)
    tracks = {str(o.id): _track(o, t, grid, 1.5 * interval, smoothing)
              for o, t in zip(doc.obstacles, times)}
    features = _map_features(doc)
    scenario = {
        "id": doc.benchmark_id or Path(source).stem,
        "version": f"commonroad-{doc.version}",
        "length": steps,
        "tracks": tracks,
        "dynamic_map_states": _lights(doc, features, grid, interval),
        "map_features": features,
        "metadata": {
            "dataset": dataset, "scenario_id": doc.benchmark_id, "id": doc.benchmark_id,
            "ts": grid - start, "sdc_id": None, "coordinate": "right-handed",
            "metadrive_processed": False, "source_file": source,
            "source_format": f"commonroad-{doc.version}", "sample_rate": GRID_DT,
            "recording_id": recording_id(doc.benchmark_id or Path(source).stem),
            "time_step_declared_s": doc.time_step, "time_scale": scale,
            "state_interval_s": interval, "track_length": steps,
            "state_smoothing": None if smoothing is None else list(smoothing)},
    }
    return normalise_scenario(scenario, source=source)


def dataset_of(doc: Document) -> str:
    """'ngsim' / 'highd' / 'exid' / 'sind' from the file's source attribute or benchmark ID,
    else 'commonroad'."""
    text = f"{doc.attributes.get('source', '')} {doc.benchmark_id}".lower()
    return next((name for name, key in DATASETS if key in text), "commonroad")


def recording_id(benchmark_id: str) -> str:
    """The location a scenario was recorded at: country and map name of the benchmark ID
    without the map number ('USA_US101-4_1_T-1' -> 'USA_US101'); the split key."""
    parts = benchmark_id.split("_")
    return f"{parts[0]}_{parts[1].split('-')[0]}" if len(parts) >= 2 else benchmark_id


# ------------------------------------------------------------------------------- time


def _file_interval(doc: Document) -> float:
    """Declared seconds between consecutive states."""
    if doc.version == "2020a":
        return doc.time_step
    gaps = np.concatenate([np.diff(o.time) for o in doc.obstacles] or [np.zeros(0)])
    return float(np.round(np.median(gaps), 6)) if len(gaps) else doc.time_step


def _file_seconds(doc: Document, time: np.ndarray) -> np.ndarray:
    return time * doc.time_step if doc.version == "2020a" else np.asarray(time, np.float64)


def time_scale(doc: Document) -> int:
    """k: how many declared intervals really pass between consecutive states (module
    docstring); 1 when the states agree with the declared interval or no one moves."""
    ratios = []
    for o in doc.obstacles:
        seconds = _file_seconds(doc, o.time)
        if len(seconds) < 2 or np.any(np.isnan(o.speed)):
            continue
        speed = 0.5 * (np.abs(o.speed[1:]) + np.abs(o.speed[:-1]))
        moving = speed > MIN_MOVING_SPEED
        step = np.linalg.norm(np.diff(o.xy, axis=0), axis=1)
        ratios.append(step[moving] / (speed[moving] * np.diff(seconds)[moving]))
    ratios = np.concatenate(ratios) if ratios else np.zeros(0)
    if len(ratios) < 10:
        return 1
    ratio = float(np.median(ratios))
    nearest = int(round(ratio))
    return nearest if nearest >= 2 and abs(ratio - nearest) <= 0.1 * nearest else 1


# ----------------------------------------------------------------------------- tracks


def _track(obstacle, seconds: np.ndarray, grid: np.ndarray, max_gap: float,
           smoothing: tuple[float, int] | None = None) -> dict:
    xy, heading, velocity = obstacle.xy, obstacle.heading, _velocities(obstacle, seconds)
    if smoothing is not None:
        xy, heading, velocity = smooth_states(seconds, xy, heading, velocity, *smoothing)
    xy, heading, velocity, valid = resample_states(seconds, xy, heading, velocity, grid,
                                                   max_gap=max_gap)
    steps = len(grid)
    position = np.concatenate([xy, np.zeros((steps, 1))], axis=1)
    state = {"position": position, "heading": heading, "velocity": velocity, "valid": valid,
             "length": np.where(valid, obstacle.length, 0.0),
             "width": np.where(valid, obstacle.width, 0.0), "height": np.zeros(steps)}
    return {"type": _track_type(obstacle.type), "state": state,
            "metadata": {"track_length": steps, "type": obstacle.type,
                         "object_id": str(obstacle.id), "original_id": obstacle.id}}


def _track_type(kind: str) -> str:
    if kind in VEHICLE_TYPES:
        return "VEHICLE"
    if kind in CYCLIST_TYPES:
        return "CYCLIST"
    return "PEDESTRIAN" if kind == "pedestrian" else "OTHER"


def _velocities(obstacle, seconds: np.ndarray) -> np.ndarray:
    """(K, 2) world-frame velocity: recorded speed along the heading, else finite
    differences of the positions."""
    direction = np.stack([np.cos(obstacle.heading), np.sin(obstacle.heading)], axis=1)
    recorded = obstacle.speed[:, None] * direction
    if len(seconds) >= 2:
        fallback = np.stack([np.gradient(obstacle.xy[:, i], seconds) for i in range(2)], 1)
    else:
        fallback = np.zeros_like(recorded)
    return np.where(np.isnan(obstacle.speed)[:, None], fallback, recorded)


def smooth_states(times: np.ndarray, xy: np.ndarray, heading: np.ndarray, velocity: np.ndarray,
                  window_s: float, order: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Savitzky-Golay smoothed states of one track (STATE_SMOOTHING).

    Args: times (K,) s, evenly spaced; xy (K, 2) m; heading (K,) rad; velocity (K, 2) m/s.
    Returns xy (K, 2), heading (K,) wrapped, velocity (K, 2) = the smoothed positions'
    derivative, so that positions and velocities agree. A track shorter than the window, or
    with uneven times, is returned as recorded.
    """
    if len(times) < 2:
        return xy, heading, velocity
    steps = np.diff(times)
    dt = float(np.median(steps))
    window = int(round(window_s / dt)) | 1  # odd
    if len(times) < window or np.ptp(steps) > 1e-3 * dt:
        return xy, heading, velocity
    smooth = savgol_filter(xy, window, order, axis=0, mode="interp")
    rate = savgol_filter(xy, window, order, deriv=1, delta=dt, axis=0, mode="interp")
    angle = savgol_filter(np.unwrap(heading), window, order, mode="interp")
    return smooth, wrap_angle(angle), rate


def resample_states(times: np.ndarray, xy: np.ndarray, heading: np.ndarray,
                    velocity: np.ndarray, grid: np.ndarray, *, max_gap: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """States at K increasing times (s) -> the G grid times (s).

    Args: times (K,), xy (K, 2) m, heading (K,) rad, velocity (K, 2) m/s world frame;
      grid (G,) s; max_gap: s, longer intervals between states are not bridged.
    Returns: xy (G, 2), heading (G,) wrapped, velocity (G, 2), valid (G,) bool; zeros where
      invalid. Cubic Hermite between the two states around each grid time, the velocities as
      tangents; exact at the states.
    """
    count = len(grid)
    out_xy, out_v = np.zeros((count, 2)), np.zeros((count, 2))
    out_h, valid = np.zeros(count), np.zeros(count, bool)
    if len(times) == 1:
        hit = np.abs(grid - times[0]) < 1e-6
        out_xy[hit], out_h[hit], out_v[hit], valid[hit] = xy[0], heading[0], velocity[0], True
        return out_xy, out_h, out_v, valid
    inside = (grid >= times[0] - 1e-6) & (grid <= times[-1] + 1e-6)
    k = np.clip(np.searchsorted(times, grid + 1e-6, side="right") - 1, 0, len(times) - 2)
    span = times[k + 1] - times[k]
    inside &= span <= max_gap + 1e-9
    s = np.clip((grid - times[k]) / span, 0.0, 1.0)[:, None]
    p0, p1, m0, m1 = xy[k], xy[k + 1], velocity[k] * span[:, None], velocity[k + 1] * span[:, None]
    position = ((2 * s**3 - 3 * s**2 + 1) * p0 + (s**3 - 2 * s**2 + s) * m0
                + (-2 * s**3 + 3 * s**2) * p1 + (s**3 - s**2) * m1)
    rate = ((6 * s**2 - 6 * s) * p0 + (3 * s**2 - 4 * s + 1) * m0
            + (-6 * s**2 + 6 * s) * p1 + (3 * s**2 - 2 * s) * m1) / span[:, None]
    unwrapped = np.unwrap(heading)
    angle = unwrapped[k] + s[:, 0] * (unwrapped[k + 1] - unwrapped[k])
    out_xy[inside], out_v[inside] = position[inside], rate[inside]
    out_h[inside], valid[inside] = wrap_angle(angle[inside]), True
    return out_xy, out_h, out_v, valid


# -------------------------------------------------------------------------------- map


def _lane_type(lanelet, doc: Document) -> str | None:
    types, users = set(lanelet.types), set(lanelet.users)
    if "crosswalk" in types or (users and users <= {"pedestrian"}):
        return "CROSSWALK"
    if "sidewalk" in types:
        return None
    if "bicycleLane" in types or (users and users <= {"bicycle"}):
        return "LANE_BIKE_LANE"
    tags = doc.attributes.get("tags", "").split()
    if types & set(FREEWAY_TYPES) or (not types and "highway" in tags):
        return "LANE_FREEWAY"
    return "LANE_SURFACE_STREET"


def _speed_limit(lanelet, doc: Document) -> float | None:
    """m/s, from <speedLimit> or the lowest max-speed sign the lanelet references."""
    if lanelet.speed_limit is not None:
        return lanelet.speed_limit
    limits = [float(values[0]) for ref in lanelet.sign_refs for sign, values in doc.signs[ref]
              if sign in MAX_SPEED_SIGNS and values and _is_number(values[0])]
    return min(limits) if limits else None


def _is_number(text: str) -> bool:
    try:
        return np.isfinite(float(text))
    except ValueError:
        return False


def _map_features(doc: Document) -> dict:
    features, drivable = {}, []
    for lanelet in doc.lanelets.values():
        kind = _lane_type(lanelet, doc)
        if kind is None:
            continue
        if kind == "CROSSWALK":
            features[str(lanelet.id)] = {"type": kind, "polygon": _with_z(
                boundaries.lane_polygon(lanelet.left, lanelet.right))}
            continue
        centre, width = boundaries.centreline_and_widths(lanelet.left, lanelet.right)
        feature = {"type": kind, "polyline": _with_z(centre), "width": width,
                   "entry_lanes": list(lanelet.predecessors), "exit_lanes": list(lanelet.successors),
                   "left_neighbor": _neighbour(lanelet, lanelet.adjacent_left, doc),
                   "right_neighbor": _neighbour(lanelet, lanelet.adjacent_right, doc),
                   "interpolating": False}
        limit = _speed_limit(lanelet, doc)
        if limit is not None and limit > 0:
            feature["speed_limit_kmh"] = limit * 3.6
        features[str(lanelet.id)] = feature
        if kind in DRIVABLE_LANE_TYPES:
            drivable.append((lanelet.left, lanelet.right))
    for k, edge in enumerate(boundaries.outer_edges(drivable)):
        features[f"road_edge_{k}"] = {"type": "ROAD_EDGE_BOUNDARY", "polyline": _with_z(edge)}
    return features


def _neighbour(lanelet, adjacent, doc: Document) -> list[dict]:
    """[{'feature_id', index ranges}] for a same-direction adjacent lanelet, else []."""
    if adjacent is None or not adjacent[1]:
        return []
    other = doc.lanelets[adjacent[0]]
    return [{"feature_id": other.id, "self_start_index": 0,
             "self_end_index": len(lanelet.left) - 1, "neighbor_start_index": 0,
             "neighbor_end_index": len(other.left) - 1}]


def _with_z(xy: np.ndarray) -> np.ndarray:
    return np.concatenate([xy, np.zeros((len(xy), 1))], axis=1)


def _lights(doc: Document, features: dict, grid: np.ndarray, interval: float) -> dict:
    """dynamic_map_states per lanelet with a trafficLightRef (module docstring)."""
    out = {}
    file_steps = np.floor((grid - grid[0]) / interval + 1e-6).astype(int) if len(grid) else []
    for lanelet in doc.lanelets.values():
        if not lanelet.light_refs or "polyline" not in features.get(str(lanelet.id), {}):
            continue
        light = doc.lights[lanelet.light_refs[0]]
        states = [light_state(light, int(s)) for s in file_steps]
        stop = lanelet.stop_line.mean(axis=0) if lanelet.stop_line is not None else \
            features[str(lanelet.id)]["polyline"][-1, :2]
        out[str(lanelet.id)] = {"type": "TRAFFIC_LIGHT", "state": {"object_state": states},
                                "lane": lanelet.id, "stop_point": np.array([*stop, 0.0]),
                                "metadata": {"light_id": light.id, "dataset": dataset_of(doc)}}
    return out


def light_state(light, step: int) -> str:
    """The ScenarioNet lane state of a CommonRoad light at file time step `step`."""
    if not light.active:
        return "LANE_STATE_UNKNOWN"
    total = sum(duration for duration, _ in light.cycle)
    phase = (step - light.offset) % total
    for duration, color in light.cycle:
        if phase < duration:
            return LIGHT_STATES.get(color, "LANE_STATE_UNKNOWN")
        phase -= duration
    return "LANE_STATE_UNKNOWN"

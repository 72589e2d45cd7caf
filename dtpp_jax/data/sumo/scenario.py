"""A recorded SUMO run as one ScenarioNet scenario dict (see shared data/MANIFEST.md).

Conversions from SUMO's conventions: angle (degrees clockwise from north) -> yaw (radians
counter-clockwise from +x, wrapped to [-pi, pi)); front-bumper position -> box centre (half a
length back along the heading); velocity = longitudinal speed along the heading plus the
sub-lane lateral speed along the left normal (m/s, world frame).

Heading of vehicles: SUMO keeps both bumpers on the lane and reports the chord between them
as the angle, which is not the heading of a car with a fixed rear axle (off by half the arc
angle in curves). The exported heading is that of a kinematic car whose rear axle, REAR_AXLE_M
behind the box centre (nuPlan's vehicle, as the closed-loop ego uses), is dragged by the
centre: the rear axle moves straight towards the centre's new position (a tractrix), so the
rear axle always moves along the heading, as the closed-loop tracker's bicycle model does.

Only dicts, lists, str, int/float/bool/None and numpy arrays are stored, so the project's
safe unpickler reads it.
"""
from __future__ import annotations

import numpy as np

from dtpp_jax.data.sumo.geometry import sumo_angle_to_yaw
from dtpp_jax.data.sumo.recorder import STEP_S, Recording
from dtpp_jax.geometry import wrap_angle

# SUMO signal characters -> ScenarioNet lane states ('g' = green, must yield; 'u' = red+amber).
SIGNAL_STATES = {"G": "LANE_STATE_GO", "g": "LANE_STATE_GO", "y": "LANE_STATE_CAUTION",
                 "Y": "LANE_STATE_CAUTION", "u": "LANE_STATE_CAUTION", "r": "LANE_STATE_STOP",
                 "R": "LANE_STATE_STOP", "s": "LANE_STATE_STOP", "o": "LANE_STATE_FLASHING_CAUTION",
                 "O": "LANE_STATE_UNKNOWN"}
TRACK_TYPES = {"bicycle": "CYCLIST", "pedestrian": "PEDESTRIAN"}  # everything else: VEHICLE
EGO_CLASSES = ("passenger",)
REAR_AXLE_M = 1.461  # box centre to rear axle of nuPlan's vehicle (dtpp_jax.data.scenarionet)


class NoEgoError(RuntimeError):
    """No usable recording: no passenger car present for the whole recording (no ego can be
    chosen), or every attempt of a scenario had a collision or a teleport."""


def build_scenario(recording: Recording, map_features: dict, lane_ids: dict, *,
                   scenario_id: str, current_time_index: int, extra_metadata: dict) -> dict:
    """Assemble the ScenarioNet dict: id, version, length, tracks, dynamic_map_states,
    map_features, metadata (T = recording.num_steps steps of 0.1 s).

    Raises NoEgoError when no passenger car spans all T steps, ValueError on non-finite states.
    """
    num_steps = recording.num_steps
    tracks = {object_id: _track(object_id, log, num_steps)
              for object_id, log in recording.objects.items()}
    sdc_id = _choose_ego(tracks, recording)
    metadata = {
        "id": scenario_id, "scenario_id": scenario_id, "dataset": "sumo",
        "ts": (np.arange(num_steps) * STEP_S).astype(np.float32),
        "sdc_id": sdc_id, "sdc_track_index": list(tracks).index(sdc_id),
        "current_time_index": int(current_time_index), "track_length": int(num_steps),
        "coordinate": "right-handed", "metadrive_processed": False, "sample_rate": STEP_S,
        "objects_of_interest": [], "tracks_to_predict": {},
        "lane_connectivity": True, **extra_metadata,
    }
    return {"id": scenario_id, "version": "sumo-1", "length": int(num_steps), "tracks": tracks,
            "dynamic_map_states": _signal_states(recording, map_features, lane_ids),
            "map_features": map_features, "metadata": metadata}


def _track(object_id: str, log, num_steps: int) -> dict:
    """One track: state arrays with T rows (zeros where invalid) and its metadata."""
    steps = np.asarray(log.steps, np.int64)
    front = np.asarray(log.front_xyz, np.float64).reshape(-1, 3)
    yaw = sumo_angle_to_yaw(np.asarray(log.angle_deg))
    speed, lateral = np.asarray(log.speed, np.float64), np.asarray(log.lateral_speed, np.float64)
    if not (np.isfinite(front).all() and np.isfinite(yaw).all() and np.isfinite(speed).all()
            and np.isfinite(lateral).all()):
        raise ValueError(f"SUMO object {object_id!r}: non-finite position/angle/speed recorded")
    forward = np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)
    left = np.stack([-np.sin(yaw), np.cos(yaw)], axis=-1)
    centre = front.copy()
    centre[:, :2] -= 0.5 * log.length * forward  # SUMO reports the front bumper
    velocity = speed[:, None] * forward + lateral[:, None] * left
    if log.kind == "vehicle" and log.vclass != "bicycle":
        yaw = kinematic_heading(centre[:, :2], yaw[0], REAR_AXLE_M)

    def full(values: np.ndarray, width: int | None) -> np.ndarray:
        shape = (num_steps,) if width is None else (num_steps, width)
        out = np.zeros(shape, np.float32)
        out[steps] = values
        return out

    valid = np.zeros(num_steps, bool)
    valid[steps] = True
    track_type = TRACK_TYPES.get(log.vclass, "VEHICLE")
    state = {"position": full(centre, 3), "heading": full(yaw, None),
             "velocity": full(velocity, 2), "valid": valid,
             "length": np.full(num_steps, log.length, np.float32),
             "width": np.full(num_steps, log.width, np.float32),
             "height": np.full(num_steps, log.height, np.float32)}
    return {"type": track_type, "state": state,
            "metadata": {"track_length": int(num_steps), "type": track_type,
                         "object_id": object_id, "dataset": "sumo", "sumo_vclass": log.vclass,
                         "sumo_type": log.vtype}}


def kinematic_heading(centre: np.ndarray, initial_heading: float, rear_axle_m: float
                      ) -> np.ndarray:
    """Headings (T,) rad of a car whose rear axle, `rear_axle_m` behind the box centre, is
    dragged by the centre path `centre` (T, 2) m: r_t = c_t - b u_t with u_t the unit vector
    from r_{t-1} to c_t (a standing car keeps its heading). Starts at `initial_heading`."""
    direction = np.array([np.cos(initial_heading), np.sin(initial_heading)])
    rear = centre[0] - rear_axle_m * direction
    headings = np.empty(len(centre))
    headings[0] = initial_heading
    for step in range(1, len(centre)):
        towards = centre[step] - rear
        distance = np.linalg.norm(towards)
        if distance > 1e-6:
            direction = towards / distance
        rear = centre[step] - rear_axle_m * direction
        headings[step] = np.arctan2(direction[1], direction[0])
    return wrap_angle(headings)


def _choose_ego(tracks: dict, recording: Recording) -> str:
    """The passenger car valid at every step that travels furthest (ties: smallest id)."""
    best, best_distance = None, -1.0
    for object_id in sorted(tracks):
        log = recording.objects[object_id]
        if log.vclass not in EGO_CLASSES or not tracks[object_id]["state"]["valid"].all():
            continue
        xy = tracks[object_id]["state"]["position"][:, :2].astype(np.float64)
        distance = float(np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=-1)))
        if distance > best_distance:
            best, best_distance = object_id, distance
    if best is None:
        raise NoEgoError("no passenger car is present for the whole recording")
    return best


def _signal_states(recording: Recording, map_features: dict, lane_ids: dict) -> dict:
    """Per signal-controlled junction path (internal lane): T lane states and its stop point."""
    states: dict = {}
    for tls, links in recording.signal_links.items():
        history = recording.signal_states[tls]
        for link_index, (incoming, _, via) in enumerate(links):
            lane = via if via in lane_ids else incoming
            if lane not in lane_ids:
                continue  # a pedestrian crossing's signal
            feature_id = lane_ids[lane]
            start = map_features[str(feature_id)]["polyline"][0]
            states[str(feature_id)] = {
                "type": "TRAFFIC_LIGHT", "lane": int(feature_id),
                "stop_point": np.asarray(start, np.float32).reshape(3),
                "state": {"object_state": [SIGNAL_STATES.get(s[link_index], "LANE_STATE_UNKNOWN")
                                           for s in history]},
                "metadata": {"sumo_tls": tls, "sumo_link_index": link_index,
                             "sumo_lane": lane, "dataset": "sumo"},
            }
    return states

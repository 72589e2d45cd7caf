"""Synthetic ScenarioNet scenarios for the ego-test and closed-loop CLI tests: straight
lanes along +x from BASE, vehicles with chosen validity, one recorded SDC ("ego")."""
import numpy as np

STEPS = 201
BASE = np.array([1000.3, -200.7])
T = np.arange(STEPS) * 0.1


def track(kind, xy, valid=None, size=(4.5, 2.0)):
    xy = np.asarray(xy, float)
    d = np.gradient(xy, 0.1, axis=0)
    moving = np.hypot(*d.T) > 1e-3
    heading = np.where(moving, np.arctan2(d[:, 1], d[:, 0]), 0.0)
    valid = np.ones(len(xy), bool) if valid is None else np.asarray(valid, bool)
    return {"type": kind, "state": {
        "position": np.c_[xy, np.zeros(len(xy))], "heading": heading, "velocity": d,
        "valid": valid, "length": np.full(len(xy), size[0]), "width": np.full(len(xy), size[1])}}


def straight(x0, y, speed):
    return BASE + np.c_[x0 + speed * T, np.full(STEPS, y)]


def lane(points):
    return {"type": "LANE_SURFACE_STREET", "polyline": np.asarray(points, float),
            "entry_lanes": [], "exit_lanes": []}


def scenario(tracks, features=None, sdc="ego", name="synthetic"):
    x = np.arange(-150.0, 450.0, 1.0)
    features = features or {"main": lane(BASE + np.c_[x, np.zeros_like(x)]),
                            "left": lane(BASE + np.c_[x, np.full_like(x, 3.5)])}
    return {"id": name, "version": "test", "length": STEPS, "tracks": tracks,
            "dynamic_map_states": {}, "map_features": features,
            "metadata": {"sdc_id": sdc, "dataset": "test", "ts": T}}


def road_tracks():
    late = np.arange(STEPS) >= 40
    gappy = ~((np.arange(STEPS) > 30) & (np.arange(STEPS) <= 35))
    return {
        "ego": track("VEHICLE", straight(0, 0, 8.0)),
        "a": track("VEHICLE", straight(-30, 3.5, 10.0)),
        "late": track("VEHICLE", straight(-60, 0, 6.0), late),
        "gappy": track("VEHICLE", straight(-90, 3.5, 7.0), gappy),
        "parked": track("VEHICLE", np.tile(BASE + [50, -3], (STEPS, 1))),
        "short": track("VEHICLE", straight(20, 3.5, 9.0), np.arange(STEPS) <= 70),
        "walker": track("PEDESTRIAN", BASE + np.c_[10 + 1.2 * T, np.full(STEPS, -6.0)]),
    }

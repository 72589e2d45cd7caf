"""SUMO scenario generation: deterministic, valid ScenarioNet layout, plausible motion."""
import json

import numpy as np
import pytest

pytest.importorskip("sumo", reason="optional SUMO extra not installed (pip install -e .[sumo])")
pytest.importorskip("sumolib", reason="optional SUMO extra not installed (pip install -e .[sumo])")
pytest.importorskip("libsumo", reason="optional SUMO extra not installed (pip install -e .[sumo])")

from dtpp_jax.data import safe_pickle  # noqa: E402
from dtpp_jax.data.sumo import (INDEX_FILE, ensure_default_dataset,  # noqa: E402
                                generate_scenarios)

pytestmark = pytest.mark.sumo

KINDS = ("arterial", "grid_tls", "merge")
SMALL = {"kinds": KINDS, "duration_s": 8.0, "warmup_s": 40.0, "progress": False}
T = 81
LANE_STATES = {"LANE_STATE_GO", "LANE_STATE_CAUTION", "LANE_STATE_STOP",
               "LANE_STATE_FLASHING_CAUTION", "LANE_STATE_UNKNOWN"}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two runs with seed 7 and one with seed 8 (3, 3 and 1 scenarios)."""
    first = generate_scenarios(tmp_path_factory.mktemp("a"), num_scenarios=3, seed=7, **SMALL)
    again = generate_scenarios(tmp_path_factory.mktemp("b"), num_scenarios=3, seed=7, **SMALL)
    other = generate_scenarios(tmp_path_factory.mktemp("c"), num_scenarios=1, seed=8, **SMALL)
    return first, again, other


@pytest.fixture(scope="module")
def scenarios(runs):
    loaded = [safe_pickle.load(path) for path in runs[0]]
    return {sd["metadata"]["sumo_kind"]: sd for sd in loaded}


def test_same_seed_same_bytes_other_seed_differs(runs):
    first, again, other = runs
    assert [p.name for p in first] == [p.name for p in again]
    for a, b in zip(first, again):
        assert a.read_bytes() == b.read_bytes(), a.name
    base, changed = safe_pickle.load(first[0]), safe_pickle.load(other[0])
    base_ego = base["tracks"][base["metadata"]["sdc_id"]]["state"]["position"]
    other_ego = changed["tracks"][changed["metadata"]["sdc_id"]]["state"]["position"]
    assert base_ego.shape == other_ego.shape and not np.array_equal(base_ego, other_ego)
    index = json.loads((first[0].parent / INDEX_FILE).read_text())
    assert [e["file"] for e in index["scenarios"]] == [p.name for p in first]
    assert [e["kind"] for e in index["scenarios"]] == list(KINDS)


def test_layout_and_track_states(scenarios):
    for kind, sd in scenarios.items():
        assert list(sd) == ["id", "version", "length", "tracks", "dynamic_map_states",
                            "map_features", "metadata"], kind
        assert sd["length"] == T
        meta = sd["metadata"]
        assert meta["dataset"] == "sumo" and meta["current_time_index"] == 20
        np.testing.assert_allclose(meta["ts"], np.arange(T) * 0.1, atol=1e-5)
        ego = sd["tracks"][meta["sdc_id"]]
        assert ego["type"] == "VEHICLE" and ego["state"]["valid"].all(), kind
        assert list(sd["tracks"]).index(meta["sdc_id"]) == meta["sdc_track_index"]
        for track_id, track in sd["tracks"].items():
            state = track["state"]
            assert track["type"] in ("VEHICLE", "PEDESTRIAN", "CYCLIST")
            assert state["position"].shape == (T, 3) and state["velocity"].shape == (T, 2)
            assert state["heading"].shape == (T,) and state["valid"].dtype == bool
            for key in ("length", "width", "height"):
                assert state[key].shape == (T,) and (state[key] > 0).all(), (track_id, key)
            valid = state["valid"]
            assert valid.any(), track_id
            for key in ("position", "velocity", "heading"):
                assert np.isfinite(state[key][valid]).all(), (track_id, key)
                assert not state[key][~valid].any(), (track_id, key)
            assert (np.abs(state["heading"][valid]) <= np.pi + 1e-6).all()


def test_headings_follow_motion_and_speeds_plausible(scenarios):
    for kind, sd in scenarios.items():
        heading_errors, speed_errors = [], []
        for track in sd["tracks"].values():
            state = track["state"]
            both = state["valid"][1:] & state["valid"][:-1]
            step = np.diff(state["position"][:, :2].astype(np.float64), axis=0) / 0.1
            moving = both & (np.linalg.norm(step, axis=-1) > 3.0)
            direction = np.arctan2(step[:, 1], step[:, 0])
            error = (direction - state["heading"][1:] + np.pi) % (2 * np.pi) - np.pi
            heading_errors.append(np.abs(error[moving]))
            speed = np.linalg.norm(state["velocity"], axis=-1)
            assert (speed[state["valid"]] < 45.0).all(), kind
            speed_errors.append(np.abs(np.linalg.norm(step, axis=-1) - speed[1:])[both])
        heading_errors = np.concatenate(heading_errors)
        speed_errors = np.concatenate(speed_errors)
        assert heading_errors.size > 100, kind
        assert np.median(heading_errors) < 0.02 and np.percentile(heading_errors, 95) < 0.2, kind
        assert np.median(speed_errors) < 0.05 and np.percentile(speed_errors, 95) < 1.0, kind


def test_lane_graph_ids_exist_and_pass_through_junctions(scenarios):
    for kind, sd in scenarios.items():
        features = sd["map_features"]
        lanes = {int(k): f for k, f in features.items() if f["type"].startswith("LANE_")}
        assert lanes and any(f["interpolating"] for f in lanes.values()), kind
        for lane_id, lane in lanes.items():
            assert lane["polyline"].dtype == np.float32 and lane["polyline"].shape[1] == 3
            assert len(lane["polyline"]) >= 2 and np.isfinite(lane["polyline"]).all()
            assert lane["speed_limit_kmh"] > 0
            for successor in lane["exit_lanes"]:
                assert successor in lanes, (kind, lane_id, successor)
                assert lane_id in lanes[successor]["entry_lanes"]
                gap = np.linalg.norm(lane["polyline"][-1, :2] - lanes[successor]["polyline"][0, :2])
                assert gap < 1.0, (kind, lane_id, successor, gap)
            if lane["interpolating"]:  # junction lanes always lead from and to a road
                assert lane["entry_lanes"] and lane["exit_lanes"], (kind, lane_id)
        types = {f["type"] for f in features.values()}
        assert "ROAD_EDGE_BOUNDARY" in types, kind
        if kind in ("arterial", "grid_tls"):
            crosswalks = [f for f in features.values() if f["type"] == "CROSSWALK"]
            assert crosswalks and all(c["polygon"].shape == (4, 3) for c in crosswalks), kind
            assert any(t["type"] == "PEDESTRIAN" for t in sd["tracks"].values()), kind


def _nearest_road_lane(points: np.ndarray, lanes: list) -> np.ndarray:
    """Index into `lanes` of the nearest centre-line point, per point (P, 2) -> (P,)."""
    distances = [np.min(np.linalg.norm(points[:, None] - lane["polyline"][None, :, :2], axis=-1),
                        axis=1) for lane in lanes]
    return np.argmin(np.stack(distances, axis=1), axis=1)


@pytest.mark.parametrize("kind", ["arterial", "merge"])
def test_lane_changes_seen_in_the_tracks(scenarios, kind):
    sd = scenarios[kind]
    lanes = [f for f in sd["map_features"].values()
             if f["type"].startswith("LANE_") and not f["interpolating"]]
    edge_of = [lane["sumo_id"].rsplit("_", 1)[0] for lane in lanes]
    changes = 0
    for track in sd["tracks"].values():
        if track["type"] != "VEHICLE":
            continue
        state = track["state"]
        nearest = _nearest_road_lane(state["position"][state["valid"], :2].astype(np.float64),
                                     lanes)
        changes += sum(int(a != b and edge_of[a] == edge_of[b])
                       for a, b in zip(nearest[:-1], nearest[1:]))
    assert changes >= 1, kind
    # SUMO's own lane changes (lane id within one road); 8 s of careful drivers on one network
    # may hold none, both multi-lane networks together do
    assert sum(scenarios[k]["metadata"]["num_lane_changes"] for k in ("arterial", "merge")) >= 1


def test_traffic_lights_have_states_on_junction_lanes(scenarios):
    sd = scenarios["grid_tls"]
    signals = sd["dynamic_map_states"]
    assert signals
    seen = set()
    for lane_id, signal in signals.items():
        lane = sd["map_features"][lane_id]
        assert signal["type"] == "TRAFFIC_LIGHT" and signal["lane"] == int(lane_id)
        assert lane["interpolating"]
        np.testing.assert_allclose(signal["stop_point"], lane["polyline"][0])
        states = signal["state"]["object_state"]
        assert len(states) == T and set(states) <= LANE_STATES
        seen |= set(states)
    assert {"LANE_STATE_GO", "LANE_STATE_STOP"} <= seen


@pytest.mark.parametrize("bad, message", [
    ({"kinds": ("grid_tls", "highway")}, "highway"),
    ({"kinds": "merge"}, "string"),
    ({"num_scenarios": 0}, "num_scenarios"),
    ({"duration_s": 0.0}, "duration_s"),
])
def test_bad_arguments_are_rejected(tmp_path, bad, message):
    args = {"num_scenarios": 1, "seed": 0, "kinds": ("merge",), **bad}
    with pytest.raises(ValueError, match=message):
        generate_scenarios(tmp_path, **args)


def test_default_dataset_is_made_once_and_repaired(tmp_path):
    small = {"num_scenarios": 1, "duration_s": 3.0, "warmup_s": 20.0, "progress": False}
    folder = ensure_default_dataset(tmp_path, **small)
    files = sorted(folder.glob("*.pkl"))
    assert len(files) == 1
    stamp = files[0].stat().st_mtime_ns
    assert ensure_default_dataset(tmp_path, **small) == folder
    assert files[0].stat().st_mtime_ns == stamp  # reused, not regenerated
    content = files[0].read_bytes()
    files[0].write_bytes(content[:100])  # truncated: incomplete, so it is rebuilt
    ensure_default_dataset(tmp_path, **small)
    assert files[0].read_bytes() == content
    with pytest.raises(ValueError, match="unknown option"):
        ensure_default_dataset(tmp_path, scenarios=3)

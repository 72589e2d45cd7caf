"""Argoverse 2 reader on the shared forecasting scenario and sensor log (skipped without
/work/shared/data or without pyarrow, the `av2` extra)."""
import json

import numpy as np
import pytest

pytest.importorskip("pyarrow", reason="the av2 extra (pyarrow) is not installed")

from dtpp_jax.data import argoverse2 as av2
from dtpp_jax.data import boundaries
from dtpp_jax.data import scenario_format
from dtpp_jax.data import scenarionet as sn
from tests.shared_data import DATA, require

AV2 = DATA / "argoverse2"
FORECAST = AV2 / "forecasting" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
SENSOR = AV2 / "sensor" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


def _drivable_areas(folder):
    archive = json.loads(next(folder.glob("**/log_map_archive_*.json")).read_text())
    return [np.array([[p["x"], p["y"]] for p in area["area_boundary"]])
            for area in archive["drivable_areas"].values()], archive


def _moving_vehicle_checks(scenario, folder):
    """Over the steps of moving vehicles (> 2 m/s): the fraction inside the map's drivable
    areas, the same among steps within 3 m of a lane centre-line point (the forecasting map
    is cropped to the focal track's surroundings), and the fraction whose heading lies
    within 0.3 rad of the direction of motion."""
    areas, _ = _drivable_areas(folder)
    lane_points = np.concatenate([f["polyline"] for f in scenario["map_features"].values()
                                  if f["type"].startswith("LANE_")])
    inside, near, aligned = [], [], []
    for track in scenario["tracks"].values():
        state = track["state"]
        if track["type"] != "VEHICLE":
            continue
        pair = state["valid"][1:] & state["valid"][:-1]
        step = np.diff(state["position"], axis=0)
        moving = pair & (np.linalg.norm(step, axis=1) / 0.1 > 2.0)
        if not moving.any():
            continue
        direction = np.arctan2(step[moving, 1], step[moving, 0])
        turn = np.angle(np.exp(1j * (direction - state["heading"][1:][moving])))
        aligned += list(np.abs(turn) < 0.3)
        points = state["position"][1:][moving]
        inside += list(np.any([boundaries.points_in_polygon(points, a) for a in areas], axis=0))
        gap = np.min(np.linalg.norm(points[:, None] - lane_points[None], axis=-1), axis=1)
        near += list(gap < 3.0)
    inside, near = np.array(inside), np.array(near)
    return inside.mean(), inside[near].mean(), np.mean(aligned)


def _load(folder):
    return av2.load_scenario(require(folder))


def test_find_inputs_lists_the_log_folders():
    found = av2.find_inputs(require(AV2))
    assert FORECAST in found and SENSOR in found and len(found) == 4


def test_city_frame_boxes_follow_the_forecasting_conventions():
    # The forecasting scenario is recorded in the city frame, headings along the motion; the
    # sensor log's ego-frame cuboids moved into the city frame must read at least as well
    # (a wrong pose composition puts them off the roads and turns their headings).
    reference = _moving_vehicle_checks(_load(FORECAST), FORECAST)
    inside, inside_near_lanes, aligned = _moving_vehicle_checks(_load(SENSOR), SENSOR)
    assert reference[1] > 0.9 and reference[2] > 0.85
    assert inside > 0.95 and inside_near_lanes >= reference[1] and aligned >= reference[2]


def test_sensor_ego_is_the_sdc_at_the_recorded_poses():
    from pyarrow import feather

    scenario = _load(SENSOR)
    assert scenario["metadata"]["sdc_id"] == "ego"
    poses = feather.read_table(SENSOR / "city_SE3_egovehicle.feather").to_pydict()
    stamps = np.asarray(scenario["metadata"]["timestamps_ns"])
    row = {t: i for i, t in enumerate(poses["timestamp_ns"])}
    rows = [row[t] for t in stamps]
    expected = np.stack([np.asarray(poses["tx_m"])[rows], np.asarray(poses["ty_m"])[rows]], 1)
    state = scenario["tracks"]["ego"]["state"]
    rear = state["position"] - scenario_format.REAR_AXLE_OFFSET_M * np.stack(
        [np.cos(state["heading"]), np.sin(state["heading"])], 1)
    np.testing.assert_allclose(rear, expected, atol=1e-6)
    assert np.allclose(np.diff(scenario["metadata"]["ts"]), 0.1, atol=0.005)


def test_lane_graph_and_crosswalks_match_the_map():
    scenario = _load(SENSOR)
    _, archive = _drivable_areas(SENSOR)
    for segment in archive["lane_segments"].values():
        feature = scenario["map_features"][str(segment["id"])]
        assert feature["exit_lanes"] == segment["successors"]
        assert feature["entry_lanes"] == segment["predecessors"]
    crosswalks = [f for f in scenario["map_features"].values() if f["type"] == "CROSSWALK"]
    assert len(crosswalks) == len(archive["pedestrian_crossings"])


def test_round_trip_into_scene_with_crosswalks():
    prep = sn.prepare_scenario(_load(FORECAST), source=str(FORECAST))
    assert prep.sdc_id == "AV" and prep.current_index == 49
    samples = sn.scenario_samples(prep, min_future_steps=30)  # cut_sample validates them
    assert samples and all(s.scene.route_lanes_valid.any() for s in samples)
    assert any(s.scene.crosswalks_valid.any() for s in samples)


def test_missing_column_names_the_file_and_column(tmp_path):
    from pyarrow import feather

    folder = tmp_path / "log"
    (folder / "map").mkdir(parents=True)
    table = feather.read_table(require(SENSOR) / "annotations.feather")
    feather.write_feather(table.drop(["qz"]), folder / "annotations.feather")
    (folder / "city_SE3_egovehicle.feather").symlink_to(SENSOR / "city_SE3_egovehicle.feather")
    with pytest.raises(av2.Argoverse2FormatError, match=r"annotations\.feather.*'qz'"):
        av2.load_scenario(folder)

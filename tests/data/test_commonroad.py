"""CommonRoad reader: constructed files with known answers, and the shared NGSIM / highD /
exiD / SinD files (skipped when /work/shared/data is absent)."""
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from dtpp_jax.data import boundaries, commonroad
from dtpp_jax.data import scenarionet as sn
from dtpp_jax.data.commonroad_xml import CommonRoadFormatError
from tests.shared_data import DATA, require

CR = DATA / "commonroad"
NGSIM = CR / "ngsim" / "USA_US101-22_1_T-1.xml"
NGSIM_SHORT = CR / "ngsim" / "USA_US101-1_1_T-1.xml"
HIGHD = CR / "highd" / "DEU_LocationAUpper26-1_263008_T-3083.cr.xml"
EXID = CR / "exid" / "DEU_AachenBrand-1_43225_T-300.cr.xml"
SIND = CR / "sind" / "CHN_SIND-831_1_T-75.cr.xml"
MAX_SPEED = {"VEHICLE": 50.0, "CYCLIST": 25.0, "PEDESTRIAN": 5.0}  # m/s, physical bounds


def _lanelet(lanelet_id, y0, y1, successor=None, adjacent_left=None):
    xs = [0.0, 10.0, 20.0]
    points = lambda y: "".join(f"<point><x>{x}</x><y>{y}</y></point>" for x in xs)
    links = f'<successor ref="{successor}"/>' if successor else ""
    links += f'<adjacentLeft ref="{adjacent_left}" drivingDir="same"/>' if adjacent_left else ""
    return (f'<lanelet id="{lanelet_id}"><leftBound>{points(y1)}</leftBound>'
            f'<rightBound>{points(y0)}</rightBound>{links}</lanelet>')


def _obstacle(times, xs, speed, dt_tag="2020a"):
    def state(t, x):
        return (f"<time><exact>{t}</exact></time><position><point><x>{x}</x><y>1.75</y></point>"
                f"</position><orientation><exact>0.0</exact></orientation>"
                f"<velocity><exact>{speed}</exact></velocity>")
    first = f"<initialState>{state(times[0], xs[0])}</initialState>"
    rest = "".join(f"<state>{state(t, x)}</state>" for t, x in zip(times[1:], xs[1:]))
    return (f'<dynamicObstacle id="7"><type>car</type><shape><rectangle><length>4.0</length>'
            f'<width>2.0</width></rectangle></shape>{first}<trajectory>{rest}</trajectory>'
            f'</dynamicObstacle>')


def _write(tmp_path, body, time_step=0.2, name="DEU_Test-1_1_T-1.xml"):
    path = tmp_path / name
    path.write_text(f'<?xml version="1.0"?><commonRoad commonRoadVersion="2020a" '
                    f'benchmarkID="{name[:-4]}" timeStepSize="{time_step}">{body}</commonRoad>')
    return path


def _two_lanes():
    return _lanelet(1, 0.0, 3.5, adjacent_left=2) + _lanelet(2, 3.5, 7.0)


def test_five_hz_states_are_interpolated_on_the_10_hz_grid(tmp_path):
    # 5 Hz states at constant 10 m/s along x: the Hermite spline reproduces uniform motion.
    steps = np.arange(5)
    path = _write(tmp_path, _two_lanes() + _obstacle(steps, 2.0 * steps, 10.0))
    scenario = commonroad.load_scenario(path)
    state = scenario["tracks"]["7"]["state"]
    assert scenario["length"] == 9 and scenario["metadata"]["time_scale"] == 1
    np.testing.assert_allclose(scenario["metadata"]["ts"], 0.1 * np.arange(9), atol=1e-12)
    np.testing.assert_allclose(state["position"][:, 0], np.arange(9) * 1.0, atol=1e-9)
    np.testing.assert_allclose(state["velocity"], np.tile([10.0, 0.0], (9, 1)), atol=1e-9)
    assert state["valid"].all() and scenario["metadata"]["sdc_id"] is None


def test_declared_step_contradicted_by_the_states_is_scaled(tmp_path):
    # Declared 0.1 s, but at 10 m/s the car moves 2 m per state: states are 0.2 s apart.
    steps = np.arange(12)
    path = _write(tmp_path, _two_lanes() + _obstacle(steps, 2.0 * steps, 10.0), time_step=0.1)
    scenario = commonroad.load_scenario(path)
    assert scenario["metadata"]["time_scale"] == 2
    assert scenario["length"] == 23
    speed = np.diff(scenario["tracks"]["7"]["state"]["position"][:, 0]) / 0.1
    np.testing.assert_allclose(speed, 10.0, atol=1e-9)


def test_lane_centre_width_edges_and_neighbours_from_bounds(tmp_path):
    scenario = commonroad.load_scenario(_write(tmp_path, _two_lanes() + _obstacle([0, 1], [0, 2],
                                                                                  10.0)))
    lane = scenario["map_features"]["1"]
    np.testing.assert_allclose(lane["polyline"][:, 1], 1.75)
    np.testing.assert_allclose(lane["width"], 1.75)
    assert [n["feature_id"] for n in lane["left_neighbor"]] == [2]
    assert scenario["map_features"]["2"]["right_neighbor"] == []  # not recorded that way
    edges = [f["polyline"] for f in scenario["map_features"].values()
             if f["type"] == "ROAD_EDGE_BOUNDARY"]
    # The shared boundary y = 3.5 is not an edge; the outer ones y = 0 and y = 7 are.
    assert sorted(float(e[0, 1]) for e in edges) == [0.0, 7.0]


def test_outer_edges_of_overlapping_lanes():
    # A lane crossing another one: the covered parts of its boundaries are not edges.
    x = np.linspace(0.0, 20.0, 21)
    along = (np.stack([x, np.full_like(x, 2.0)], 1), np.stack([x, np.zeros_like(x)], 1))
    y = np.linspace(-10.0, 10.0, 21)
    across = (np.stack([np.full_like(y, 9.0), y], 1), np.stack([np.full_like(y, 11.0), y], 1))
    edges = boundaries.outer_edges([along, across])
    for edge in edges:
        inside_along = (edge[:, 1] > 0.05) & (edge[:, 1] < 1.95) & (edge[:, 0] > 0) & \
            (edge[:, 0] < 20)
        inside_across = (edge[:, 0] > 9.05) & (edge[:, 0] < 10.95)
        assert not np.any(inside_along | inside_across)
    crossing_side = [e for e in edges if np.allclose(e[:, 0], 9.0)]
    assert crossing_side and all(np.all(np.abs(e[:, 1]) >= 2.0 - 1e-9) or np.all(e[:, 1] <= 0)
                                 for e in crossing_side)


def test_bad_files_name_the_file_and_the_element(tmp_path):
    good = _write(tmp_path, _two_lanes() + _obstacle([0, 1], [0, 2], 10.0))
    text = good.read_text()
    truncated = tmp_path / "truncated.xml"
    truncated.write_text(text[: len(text) // 2])
    with pytest.raises(CommonRoadFormatError, match=r"truncated\.xml: not well-formed XML"):
        commonroad.load_scenario(truncated)
    dangling = _write(tmp_path, _lanelet(1, 0.0, 3.5, successor=99) + _lanelet(2, 3.5, 7.0),
                      name="DEU_Dangling-1_1_T-1.xml")
    with pytest.raises(CommonRoadFormatError, match=r"Dangling.*lanelet id=1.*successor "
                                                    r"ref=99.*no lanelet 99"):
        commonroad.load_scenario(dangling)
    nan = _write(tmp_path, _two_lanes() + _obstacle([0, 1], ["0", "NaN"], 10.0),
                 name="DEU_Nan-1_1_T-1.xml")
    with pytest.raises(CommonRoadFormatError, match=r"Nan.*dynamicObstacle id=7.*state 1.*<x>"):
        commonroad.load_scenario(nan)


def test_recording_id_is_the_location():
    assert commonroad.recording_id("USA_US101-4_1_T-1") == "USA_US101"
    assert commonroad.recording_id("USA_US101-18_1_T-1") == "USA_US101"
    assert commonroad.recording_id("NGSIM_Peachtree_7") == "NGSIM_Peachtree"
    assert commonroad.recording_id("CHN_SIND-831_75_T-150") == "CHN_SIND"


# ------------------------------------------------------------------------ shared files


@pytest.mark.parametrize("path, scale", [(NGSIM, 1), (HIGHD, 2), (EXID, 1), (SIND, 5)])
def test_tracks_are_continuous_and_move_at_their_recorded_speed(path, scale):
    scenario = commonroad.load_scenario(require(path))
    assert scenario["metadata"]["time_scale"] == scale
    assert np.allclose(np.diff(scenario["metadata"]["ts"]), 0.1)
    for track_id, track in scenario["tracks"].items():
        state = track["state"]
        valid = state["valid"]
        assert np.all(np.diff(np.flatnonzero(valid)) == 1), track_id  # one valid run
        pair = valid[1:] & valid[:-1]
        moved = np.linalg.norm(np.diff(state["position"], axis=0), axis=1)[pair] / 0.1
        assert moved.max(initial=0.0) < MAX_SPEED.get(track["type"], 50.0), track_id
        if track["type"] == "VEHICLE" and pair.sum() > 10:
            speed = np.linalg.norm(state["velocity"], axis=1)[1:][pair]
            # Motion between steps agrees with the recorded speed (wrong time steps do not).
            assert np.median(np.abs(moved - speed)) < 0.1 * np.median(speed) + 0.3, track_id


def test_smoothing_recovers_a_noisy_track_and_keeps_it_consistent():
    times = np.arange(80) * 0.1
    truth = np.stack([12.0 * times + 0.5 * times**2, 0.2 * times], axis=1)  # accelerating
    rng = np.random.default_rng(0)
    noisy = truth + rng.normal(0.0, 0.15, truth.shape)
    heading = np.arctan2(0.2, 12.0 + times) + rng.normal(0.0, 0.05, times.shape)
    xy, yaw, velocity = commonroad.smooth_states(times, noisy, heading, np.zeros_like(noisy),
                                                 2.0, 3)
    rms = lambda error: np.sqrt(np.mean(np.sum(error**2, axis=1)))  # noqa: E731
    assert rms(xy - truth) < 0.5 * rms(noisy - truth)
    true_velocity = np.stack([12.0 + times, np.full_like(times, 0.2)], axis=1)
    assert np.median(np.linalg.norm(velocity - true_velocity, axis=1)) < 0.2
    true_yaw = np.arctan2(0.2, 12.0 + times)
    assert np.median(np.abs(yaw - true_yaw)) < 0.5 * np.median(np.abs(heading - true_yaw))
    short = commonroad.smooth_states(times[:10], noisy[:10], heading[:10], noisy[:10], 2.0, 3)
    np.testing.assert_array_equal(short[0], noisy[:10])  # shorter than the window: as recorded


def test_ngsim_states_are_smoothed_near_the_recorded_positions():
    path = require(NGSIM)
    scenario = commonroad.load_scenario(path)
    assert scenario["metadata"]["state_smoothing"] == [2.0, 3]
    raw = {str(o.id): o for o in commonroad.parse(str(path)).obstacles}
    jerky = []
    for track_id, track in scenario["tracks"].items():
        state, valid = track["state"], track["state"]["valid"]
        if track["type"] != "VEHICLE" or valid.sum() < 40:
            continue
        # Within 0.5 m of the recorded positions (NGSIM's states lie on the 10 Hz grid).
        assert np.abs(state["position"][valid, :2] - raw[track_id].xy).max() < 0.5, track_id
        speed = np.linalg.norm(np.diff(state["position"][valid, :2], axis=0), axis=1) / 0.1
        jerky.append(np.percentile(np.abs(np.diff(speed) / 0.1), 95))
    assert jerky and np.median(jerky) < 4.0  # m/s^2; about 10 as recorded


@pytest.mark.parametrize("path", [NGSIM, EXID, SIND])
def test_lane_graph_matches_the_files_successor_links(path):
    root = ET.parse(require(path)).getroot()
    scenario = commonroad.load_scenario(path)
    prep = sn.prepare_scenario(scenario, source=str(path))
    assert prep.lanes.recorded_connectivity
    for lanelet in root.findall("lanelet"):
        feature = scenario["map_features"][lanelet.get("id")]
        successors = {int(e.get("ref")) for e in lanelet.findall("successor")}
        predecessors = {int(e.get("ref")) for e in lanelet.findall("predecessor")}
        assert set(feature["exit_lanes"]) == successors
        assert set(feature["entry_lanes"]) == predecessors
        k = prep.lanes.ids.index(lanelet.get("id"))
        linked = {int(prep.lanes.ids[j]) for j in prep.lanes.successors[k]}
        reverse = {int(e.get("id")) for e in root.findall("lanelet")
                   if lanelet.get("id") in {p.get("ref") for p in e.findall("predecessor")}}
        assert linked == (successors | reverse) - {int(lanelet.get("id"))}
        left = np.array([[float(p.findtext("x")), float(p.findtext("y"))]
                         for p in lanelet.find("leftBound").findall("point")])
        right = np.array([[float(p.findtext("x")), float(p.findtext("y"))]
                          for p in lanelet.find("rightBound").findall("point")])
        np.testing.assert_allclose(feature["polyline"], 0.5 * (left + right), atol=1e-9)
        np.testing.assert_allclose(feature["width"].sum(axis=1),
                                   np.linalg.norm(left - right, axis=1), atol=1e-9)


def test_sind_lights_on_the_referencing_lanes_at_the_right_steps():
    root = ET.parse(require(SIND)).getroot()
    scenario = commonroad.load_scenario(SIND)
    prep = sn.prepare_scenario(scenario, source=str(SIND))
    colours = {"green": 0, "yellow": 1, "red": 2}
    cycles = {}
    for light in root.findall("trafficLight"):
        cycle = []
        for element in light.iter("cycleElement"):
            cycle += [element.findtext("color")] * int(element.findtext("duration"))
        cycles[light.get("id")] = cycle
    referencing = {e.get("id"): e.find("trafficLightRef").get("ref")
                   for e in root.findall("lanelet") if e.find("trafficLightRef") is not None}
    assert referencing and set(scenario["dynamic_map_states"]) == set(referencing)
    for lanelet, light in referencing.items():
        cycle = cycles[light]
        # File steps are 0.5 s apart (time_scale 5): 10 Hz step g reads file step g // 5.
        expected = [colours[cycle[(g // 5) % len(cycle)]] for g in range(scenario["length"])]
        row = prep.lanes.light_at[prep.lanes.ids.index(lanelet)]
        np.testing.assert_array_equal(row, expected)
    unlit = [k for k, lane in enumerate(prep.lanes.ids) if lane not in referencing]
    assert np.all(prep.lanes.light_at[unlit] == 3)


def test_highd_road_edges_are_the_outer_bounds_and_limit_from_the_sign():
    root = ET.parse(require(HIGHD)).getroot()
    scenario = commonroad.load_scenario(HIGHD)
    edges = [f["polyline"] for f in scenario["map_features"].values()
             if f["type"] == "ROAD_EDGE_BOUNDARY"]
    outer = []
    for lanelet in root.findall("lanelet"):
        for side, tag in (("adjacentLeft", "leftBound"), ("adjacentRight", "rightBound")):
            if lanelet.find(side) is None:
                outer.append(np.array([[float(p.findtext("x")), float(p.findtext("y"))]
                                       for p in lanelet.find(tag).findall("point")]))
    assert len(edges) == len(outer) == 2
    for bound in outer:
        assert any(len(e) == len(bound) and np.allclose(e[:, :2], bound) for e in edges)
    limits = [f.get("speed_limit_kmh") for f in scenario["map_features"].values()
              if f["type"].startswith("LANE_")]
    assert limits == [pytest.approx(33.33 * 3.6)] * 3


@pytest.mark.parametrize("path", [NGSIM, SIND])
def test_round_trip_into_scene_and_closed_loop_world(path):
    from dtpp_jax.sim import world_builder

    prep = sn.prepare_scenario(commonroad.load_scenario(require(path)), source=str(path))
    t0, future = 20, 30
    tracks = prep.tracks
    span = slice(t0, t0 + future + 1)
    travel = np.linalg.norm(tracks.xy[:, t0 + future] - tracks.xy[:, t0], axis=-1)
    movers = np.flatnonzero(np.all(tracks.valid[:, span], axis=1) & (tracks.kinds == 0)
                            & (travel > 5.0))
    ego = tracks.ids[movers[0]]
    samples = sn.scenario_samples(prep, ego_id=ego, start_index=t0, min_future_steps=future)
    assert len(samples) == 1  # cut_sample validates the Sample
    scene = samples[0].scene
    assert scene.lanes_valid.any() and scene.route_lanes_valid.any() and scene.paths_valid.any()
    world = world_builder.sim_scenario_from_scenarionet(prep, num_steps=future, t0=t0, ego_id=ego)
    assert np.asarray(world.lane_on_route).any() and np.asarray(world.lane_half_width_known).any()


def test_make_data_reports_bad_files_and_splits_by_recording(tmp_path):
    from train import make_data

    source = require(NGSIM_SHORT)
    folder = tmp_path / "in"
    folder.mkdir()
    (folder / source.name).symlink_to(source)
    text = source.read_text()
    (folder / "USA_US101-99_1_T-1.xml").write_text(text[: len(text) // 3])
    index = make_data.build(make_data.parse_args(
        ["--source", "commonroad", "--input", str(folder), "--out", str(tmp_path / "out")]))
    assert [s["input"] for s in index["skipped"]] == [str(folder / "USA_US101-99_1_T-1.xml")]
    assert "not well-formed XML" in index["skipped"][0]["reason"]
    assert sum(index["samples"].values()) > 0 and set(index["counts"]) == {"ngsim"}
    scene_ids = {str(i) for shard in index["shards"]
                 for i in np.load(tmp_path / "out" / shard["file"])["scene_id"]}
    assert scene_ids == {"ngsim:USA_US101"} and sum(index["scenes"].values()) == 1

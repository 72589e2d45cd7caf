"""ScenarioNet scenarios -> Samples: synthetic scenes with known answers, the shared real
scenes (Waymo native, Waymo converted, nuScenes), schema errors and the directory reader."""
import pickle
import time

import numpy as np
import pytest

from shared_data import SCENARIONET_DIR, require
from dtpp_jax.config import SceneConfig
from dtpp_jax.data import connectivity, safe_pickle
from dtpp_jax.data import scenario_arrays, scenario_format, scene_features
from dtpp_jax.data import scenarionet as sn
from dtpp_jax.data.polylines import geometric_successors

CFG = SceneConfig()
REAR = scenario_format.REAR_AXLE_OFFSET_M
NATIVE = ("sd_waymo_2a1e44d405a6833f.pkl", "sd_waymo_8a346109094cd5aa.pkl",
          "sd_waymo_c403d5992cab9e0.pkl")
LIGHTS_19 = "sd_waymo_238786b3cccc4a0e.pkl"
HISTORY_ONLY = "sd_waymo_fcb5b4973f486e78.pkl"
# (file, all_vehicles): Waymo native with SDC, Waymo converted with SDC, Waymo converted
# without SDC, nuScenes (ego-start origin), nuScenes (map frame, list geometry).
REAL = [("waymo/" + NATIVE[0], False), ("waymo/sd_waymo_1c365f15b70ebdbf.pkl", False),
        ("waymo/" + LIGHTS_19, True), ("nuscenes/sd_nuscenes_scene-0103.pkl", False),
        ("nuscenes/sd_nuscenes_scene-0061.pkl", False)]


# ----------------------------------------------------------------------- synthetic scene

YAW, SPEED, ORIGIN = 0.3, 10.0, np.array([100.0, 50.0])
AHEAD = np.array([np.cos(YAW), np.sin(YAW)])
LEFT = np.array([-np.sin(YAW), np.cos(YAW)])


def _track(kind, xy, heading, velocity, valid, size=(4.5, 2.0)):
    steps = len(valid)
    return {"type": kind, "metadata": {"type": kind},
            "state": {"position": np.c_[xy, np.zeros(steps)].astype(np.float32),
                      "heading": np.asarray(heading, np.float32),
                      "velocity": np.asarray(velocity, np.float32),
                      "valid": np.asarray(valid, bool),
                      "length": np.full(steps, size[0], np.float32),
                      "width": np.full(steps, size[1], np.float32),
                      "height": np.full(steps, 1.5, np.float32)}}


def _line(s0, s1, offset=0.0, step=1.0):
    s = np.arange(s0, s1 + 1e-9, step)
    return (ORIGIN + s[:, None] * AHEAD + offset * LEFT).astype(np.float32)


def synthetic(steps=101, light="LANE_STATE_STOP"):
    """Ego drives straight at 10 m/s along lane_a -> lane_b (heading YAW); 25 parked agents
    (5 of them appear only after t0 = 20), a cone, one mover; a crosswalk ahead."""
    t = np.arange(steps) * 0.1
    ego_xy = ORIGIN + (SPEED * t)[:, None] * AHEAD
    tracks = {"ego": _track("VEHICLE", ego_xy, np.full(steps, YAW + 2 * np.pi),  # not wrapped
                            np.tile(SPEED * AHEAD, (steps, 1)), np.ones(steps, bool))}
    rng = np.random.default_rng(0)
    for k in range(25):
        xy = ORIGIN + rng.uniform(-60, 60, 2)
        valid = np.ones(steps, bool) if k < 20 else np.arange(steps) > 30
        kind = ("VEHICLE", "PEDESTRIAN", "CYCLIST")[k % 3]
        tracks[f"a{k}"] = _track(kind, np.tile(xy, (steps, 1)), np.full(steps, k * 0.5),
                                 np.zeros((steps, 2)), valid)
    tracks["cone"] = _track("TRAFFIC_CONE", np.tile(ORIGIN + 3 * AHEAD, (steps, 1)),
                            np.zeros(steps), np.zeros((steps, 2)), np.ones(steps, bool))
    mover_xy = ORIGIN - 5 * LEFT + (5.0 * t)[:, None] * AHEAD
    tracks["mover"] = _track("VEHICLE", mover_xy, np.full(steps, YAW),
                             np.tile(5.0 * AHEAD, (steps, 1)), np.ones(steps, bool))
    lane = lambda line, **kw: {"type": "LANE_SURFACE_STREET", "polyline": line,  # noqa: E731
                               "entry_lanes": [], "exit_lanes": [], **kw}
    crossing = ORIGIN + 60 * AHEAD
    features = {
        "lane_a": lane(_line(-200, 40), speed_limit_mph=30.0),
        "lane_b": lane(_line(40, 400)),
        "left": lane(_line(-200, 400, offset=3.5)),
        "opposite": lane(_line(-200, 400, offset=-3.5)[::-1].copy()),
        "bike": {"type": "LANE_BIKE_LANE", "polyline": _line(-200, 400, offset=6.0)},
        "xwalk": {"type": "CROSSWALK", "polygon": np.array(
            [crossing + a * AHEAD + b * LEFT for a, b in ((-2, -8), (2, -8), (2, 8), (-2, 8))])},
        "edge": {"type": "ROAD_EDGE_BOUNDARY", "polyline": [(0.0, 0.0), (1.0, 1.0)]},
    }
    lights = {"lane_b": {"type": "TRAFFIC_LIGHT", "lane": "lane_b",
                         "state": {"object_state": [light] * steps},
                         "stop_point": np.r_[features["lane_b"]["polyline"][0], 0.0]}}
    return {"id": "synthetic", "version": "test", "length": steps, "tracks": tracks,
            "dynamic_map_states": lights, "map_features": features,
            "metadata": {"sdc_id": "ego", "dataset": "waymo", "ts": t}}


@pytest.fixture(scope="module")
def synthetic_sample():
    (sample,) = sn.scenario_samples(synthetic(), build_paths=True)
    return sample


def test_ego_in_its_own_frame(synthetic_sample):
    scene, truth = synthetic_sample.scene, synthetic_sample.truth
    steps = np.arange(-20, 1)
    expected_past = np.zeros((21, 7))
    expected_past[:, 0], expected_past[:, 3] = steps * 1.0, SPEED  # 1 m per step, body vx
    np.testing.assert_allclose(scene.ego_past, expected_past, atol=2e-4)
    expected_future = np.zeros((80, 3))
    expected_future[:, 0] = np.arange(1, 81) * 1.0
    np.testing.assert_allclose(truth.ego_future, expected_future, atol=2e-4)
    assert truth.ego_future_valid.all()


def test_agents_nearest_first_and_only_present_ones(synthetic_sample):
    scene, truth = synthetic_sample.scene, synthetic_sample.truth
    sd = synthetic()
    ego_rear = sd["tracks"]["ego"]["state"]["position"][20, :2] - REAR * AHEAD
    present = {k: np.linalg.norm(tr["state"]["position"][20, :2] - ego_rear)
               for k, tr in sd["tracks"].items()
               if k not in ("ego", "cone") and tr["state"]["valid"][20]}
    expected = np.sort(list(present.values()))[:20]
    got = np.linalg.norm(scene.agents_past[:, -1, :2], axis=-1)
    np.testing.assert_allclose(got, expected, atol=1e-3)
    assert scene.agents_valid.all() and len(present) == 21  # 20 parked + mover, cone excluded
    one_hot = scene.agents_past[:, :, 8:]
    np.testing.assert_array_equal(one_hot.sum(-1), 1.0)
    np.testing.assert_allclose(scene.agents_past[:, -1, 6:8], [[4.5, 2.0]] * 20)
    assert truth.agents_future_valid.all()  # parked agents stay observed


def test_lanes_cut_to_radius_and_resampled_by_arc_length(synthetic_sample):
    scene = synthetic_sample.scene
    rows = scene.lanes_valid[:, 0]
    assert rows.sum() == 4  # lane_a, left, opposite, lane_b; the bike lane is not drivable
    lanes = scene.lanes[rows]
    assert np.all(np.linalg.norm(lanes[..., :2], axis=-1) <= scene_features.MAP_RADIUS_M + 1e-3)
    spacing = np.linalg.norm(np.diff(lanes[..., :2], axis=1), axis=-1)
    np.testing.assert_allclose(spacing, spacing[:, :1] * np.ones_like(spacing), rtol=1e-3)
    nearest = np.linalg.norm(lanes[..., :2], axis=-1).min(axis=1)
    assert np.all(np.diff(nearest) >= -spacing.max())  # sorted up to the resampling step
    # Headings: along the ego (0), the opposite lane (pi); lane_b starts 21.46 m ahead.
    np.testing.assert_allclose(np.cos(lanes[..., 2]).mean(axis=1), [1, 1, -1, 1], atol=1e-4)
    lane_b = np.argmin(np.abs(lanes[:, 0, 0] - (40 - 20 + REAR)) + np.abs(lanes[:, 0, 1]))
    np.testing.assert_allclose(lanes[lane_b, 0, :2], [20 + REAR, 0.0], atol=1e-3)
    lights = lanes[..., 3:]
    np.testing.assert_array_equal(lights.sum(-1), 1.0)
    expected = np.tile([0, 0, 0, 1.0], (4, 1))
    expected[lane_b] = [0, 0, 1, 0]  # red
    np.testing.assert_array_equal(lights[:, 0], expected)
    assert np.all(scene.lanes[~rows] == 0)


def test_route_crosswalk_speed_limit_and_paths(synthetic_sample):
    scene = synthetic_sample.scene
    route = scene.route_lanes[scene.route_lanes_valid[:, 0]]
    assert len(route) == 2  # lane_a and lane_b: the lanes the future drives on
    np.testing.assert_allclose(route[..., 1], 0.0, atol=1e-3)
    cross = scene.crosswalks[scene.crosswalks_valid[:, 0]]
    assert len(cross) == 1
    along = 60 - 20 + REAR
    assert np.all(np.abs(cross[0, :, 0] - along) <= 2 + 1e-3)
    assert np.all(np.abs(cross[0, :, 1]) <= 8 + 1e-3)
    np.testing.assert_allclose(scene.speed_limit, 30 * scenario_arrays.MPH, rtol=1e-6)
    assert scene.paths_valid[0].sum() >= 600
    first = scene.paths[0, :600]
    assert np.abs(first[:, 1]).max() < 0.5 and np.abs(first[:, 2]).max() < 0.05


def test_front_filled_history_and_masked_short_future():
    (early,) = sn.scenario_samples(synthetic(), start_index=5, build_paths=False)
    past = early.scene.ego_past
    np.testing.assert_allclose(past[:15], np.repeat(past[15:16], 15, axis=0))  # before step 0
    np.testing.assert_allclose(past[15:, 0], np.arange(-5, 1) * 1.0, atol=2e-4)
    valid = early.scene.agents_past_valid[early.scene.agents_valid]
    assert not valid[:, :15].any() and valid[:, 15:].all()
    assert early.scene.agents_past[early.scene.agents_valid][:, :15, :2].any()  # filled values
    (late,) = sn.scenario_samples(synthetic(), start_index=70, min_future_steps=10,
                                  build_paths=False)
    assert late.truth.ego_future_valid.sum() == 30  # steps 71..100
    assert not late.truth.ego_future_valid[30:].any()
    assert np.all(late.truth.ego_future[30:] == 0)
    np.testing.assert_array_equal(late.truth.agents_future_valid[:, 30:], False)


def test_all_vehicles_adds_moving_vehicles_only():
    prep = sn.prepare_scenario(synthetic())
    windows, _ = sn.sample_windows(prep, all_vehicles=True)
    assert [w.ego_id for w in windows] == ["ego", "mover"]  # parked vehicles do not move
    (mover,) = sn.scenario_samples(prep, ego_id="mover", build_paths=False)
    np.testing.assert_allclose(mover.truth.ego_future[:, 0], np.arange(1, 81) * 0.5, atol=2e-4)
    with pytest.raises(KeyError, match="nobody"):
        sn.scenario_samples(prep, ego_id="nobody")


def test_stride_in_steps_or_seconds():
    sd = synthetic(steps=131)  # t0 = 20 .. 50 have a full 8 s future
    assert [w.t0 for w in sn.sample_windows(sn.prepare_scenario(sd), stride=10)[0]] == [
        20, 30, 40, 50]
    by_seconds = sn.scenario_samples(sd, stride_s=1.5, build_paths=False)
    assert len(by_seconds) == 3  # t0 = 20, 35, 50: the ego's lane_b starts 20, 5, -10 m ahead
    lane_b_start = [s.scene.route_lanes[1, 0, 0] for s in by_seconds]
    np.testing.assert_allclose(lane_b_start[:2], [20 + REAR, 5 + REAR], atol=1e-3)
    with pytest.raises(ValueError, match="stride_s"):
        sn.scenario_samples(sd, stride_s=0.0)


def test_geometric_successors_when_no_links_are_recorded():
    prep = sn.prepare_scenario(synthetic())
    index = {lane: k for k, lane in enumerate(prep.lanes.ids)}
    assert not prep.lanes.recorded_connectivity
    assert prep.lanes.successors[index["lane_a"]] == [index["lane_b"]]
    assert prep.lanes.successors[index["lane_b"]] == []


def test_history_only_log_gives_no_sample():
    sd = synthetic(steps=11)
    assert sn.scenario_samples(sd) == []
    windows, reason = sn.sample_windows(sn.prepare_scenario(sd))
    assert windows == [] and "11 steps" in reason


# --------------------------------------------------------------------------- bad input


def _broken(change):
    sd = synthetic()
    change(sd)
    return sd


BROKEN = {
    "missing tracks": (lambda sd: sd.pop("tracks"), "missing key 'tracks'"),
    "missing length": (lambda sd: sd.pop("length"), "missing key 'length'"),
    "bad length": (lambda sd: sd.update(length="91"), "'length'"),
    "position shape": (lambda sd: sd["tracks"]["a1"]["state"].update(
        position=np.zeros((100, 3))), r"tracks\['a1'\]\.state\['position'\] has shape"),
    "missing heading": (lambda sd: sd["tracks"]["a2"]["state"].pop("heading"),
                        r"tracks\['a2'\].*'heading'"),
    "nan where valid": (lambda sd: sd["tracks"]["ego"]["state"]["heading"].__setitem__(
        3, np.nan), r"tracks\['ego'\]\.state\['heading'\] has NaN/Inf at a valid step"),
    "valid not 0/1": (lambda sd: sd["tracks"]["a3"]["state"].update(
        valid=np.full(101, 0.5)), "0/1"),
    "lane without polyline": (lambda sd: sd["map_features"]["lane_a"].pop("polyline"),
                              r"map_features\['lane_a'\].*'polyline'"),
    "inf in lane": (lambda sd: sd["map_features"]["left"]["polyline"].__setitem__(
        (4, 0), np.inf), r"map_features\['left'\].*NaN or Inf"),
    "light length": (lambda sd: sd["dynamic_map_states"]["lane_b"]["state"].update(
        object_state=["LANE_STATE_GO"]), r"dynamic_map_states\['lane_b'\]"),
}


@pytest.mark.parametrize("name", list(BROKEN))
def test_schema_violations_name_the_key(name):
    change, message = BROKEN[name]
    with pytest.raises(scenario_format.ScenarioFormatError, match=message) as err:
        scenario_format.normalise_scenario(_broken(change), source="bad.pkl")
    assert "bad.pkl" in str(err.value)


def test_nan_at_invalid_steps_is_dropped():
    def hide(sd):
        state = sd["tracks"]["a21"]["state"]  # observed only after step 30
        state["position"][:10] = np.nan
        state["velocity"][:10] = np.inf
    sd = scenario_format.normalise_scenario(_broken(hide))
    assert np.all(sd["tracks"]["a21"]["state"]["position"][:10] == 0)
    (sample,) = sn.scenario_samples(sd, start_index=40, min_future_steps=50, build_paths=False)
    sample.validate()
    assert sample.scene.agents_valid.sum() == 20  # a21 present at t0 = 40, history masked


def test_directory_reader_skips_and_counts_bad_files(tmp_path):
    good = synthetic()
    good["tracks"]["a0"]["state"]["valid"] = good["tracks"]["a0"]["state"]["valid"].astype(
        np.float64)  # nuScenes-style float mask, (T, 1) boxes, list geometry
    good["tracks"]["a0"]["state"]["length"] = good["tracks"]["a0"]["state"]["length"][:, None]
    good["map_features"]["lane_a"]["polyline"] = [tuple(p) for p in
                                                  good["map_features"]["lane_a"]["polyline"]]
    data = pickle.dumps(good, protocol=4)
    files = {"good.pkl": data, "truncated.pkl": data[: len(data) // 2],
             "history_only.pkl": pickle.dumps(synthetic(steps=11)),
             "schema.pkl": pickle.dumps(_broken(lambda sd: sd.pop("map_features"))),
             "evil.pkl": pickle.dumps({"length": 1, "x": _Evil(tmp_path / "marker")}),
             "sub/typo.pkl": pickle.dumps(_broken(lambda sd: sd["map_features"]["lane_a"]
                                                  .update(exit_lanes=7)))}
    for name, content in files.items():
        (tmp_path / name).parent.mkdir(exist_ok=True)
        (tmp_path / name).write_bytes(content)
    samples, report = sn.load_scenarionet_dir(tmp_path, build_paths=False)
    assert len(samples) == 1 and report.kept == 1
    assert report.samples == [(str(tmp_path / "good.pkl"), "ego", 20)]
    assert [name for name, _ in report.empty] == [str(tmp_path / "history_only.pkl")]
    skipped = dict(report.skipped)
    assert sorted(skipped) == sorted(str(tmp_path / n) for n in
                                     ("truncated.pkl", "schema.pkl", "evil.pkl", "sub/typo.pkl"))
    assert "not a readable pickle" in skipped[str(tmp_path / "truncated.pkl")]
    assert "missing key 'map_features'" in skipped[str(tmp_path / "schema.pkl")]
    assert "refusing to load global" in skipped[str(tmp_path / "evil.pkl")]
    assert not (tmp_path / "marker").exists()
    assert "4 skipped" in report.summary()


class _Evil:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        import os
        return os.system, (f"touch {self.marker}",)


# ------------------------------------------------------------------------- real scenes


def _world_to_ego(xy, origin, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    d = np.asarray(xy, np.float64) - origin
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


@pytest.fixture(scope="module")
def real_samples():
    root = require(SCENARIONET_DIR)
    out = {}
    for name, all_vehicles in REAL:
        raw = safe_pickle.load(require(root / name))
        prep = sn.prepare_scenario(raw, source=name)
        windows, _ = sn.sample_windows(prep, all_vehicles=all_vehicles)
        windows = windows[:3]
        out[name] = (raw, windows, [sn.cut_sample(prep, w, build_paths=False) for w in windows])
    return out


@pytest.mark.parametrize("name", [n for n, _ in REAL])
def test_real_ego_future_matches_recorded_track(real_samples, name):
    raw, windows, samples = real_samples[name]
    assert samples, name
    for window, sample in zip(windows, samples):
        state = raw["tracks"][window.ego_id]["state"]
        xy = np.asarray(state["position"], np.float64)[:, :2]
        yaw = np.asarray(state["heading"], np.float64).reshape(-1)
        valid = np.asarray(state["valid"]).reshape(-1) > 0
        rear = xy - REAR * np.stack([np.cos(yaw), np.sin(yaw)], -1)
        t0 = window.t0
        fut = np.arange(t0 + 1, t0 + 81)
        np.testing.assert_array_equal(sample.truth.ego_future_valid, valid[fut])
        expected = _world_to_ego(rear[fut], rear[t0], yaw[t0])
        ok = valid[fut]
        np.testing.assert_allclose(sample.truth.ego_future[ok, :2], expected[ok], atol=2e-3)
        turn = sample.truth.ego_future[ok, 2] - (yaw[fut] - yaw[t0])[ok]
        np.testing.assert_allclose(np.cos(turn), 1.0, atol=1e-5)
        assert np.all(np.abs(sample.truth.ego_future[:, 2]) <= np.pi)
        np.testing.assert_allclose(sample.scene.ego_past[-1, :3], 0.0, atol=1e-6)
        hist = np.arange(t0 - 20, t0 + 1)
        seen = (hist >= 0) & valid[np.clip(hist, 0, None)]
        past = _world_to_ego(rear[hist[seen]], rear[t0], yaw[t0])
        np.testing.assert_allclose(sample.scene.ego_past[seen, :2], past, atol=2e-3)


@pytest.mark.parametrize("name", [n for n, _ in REAL])
def test_real_agents_are_the_nearest_present_ones(real_samples, name):
    raw, windows, samples = real_samples[name]
    for window, sample in zip(windows, samples):
        t0, tracks = window.t0, raw["tracks"]
        state = tracks[window.ego_id]["state"]
        yaw0 = float(np.asarray(state["heading"]).reshape(-1)[t0])
        rear0 = np.asarray(state["position"], np.float64)[t0, :2] - REAR * np.array(
            [np.cos(yaw0), np.sin(yaw0)])
        present = sorted(
            np.linalg.norm(np.asarray(tr["state"]["position"], np.float64)[t0, :2] - rear0)
            for tid, tr in tracks.items()
            if tid != window.ego_id and tr["type"] in scenario_arrays.AGENT_TYPES
            and np.asarray(tr["state"]["valid"]).reshape(-1)[t0] > 0)[:20]
        scene = sample.scene
        got = np.linalg.norm(scene.agents_past[scene.agents_valid, -1, :2], axis=-1)
        np.testing.assert_allclose(got, present, atol=2e-3)
        assert np.all(np.diff(got) >= 0)


@pytest.mark.parametrize("name", [n for n, _ in REAL])
def test_real_masks_consistent_and_map_within_radius(real_samples, name):
    _, _, samples = real_samples[name]
    for sample in samples:
        sample.validate()
        s, g = sample.scene, sample.truth
        np.testing.assert_array_equal(s.agents_past_valid[:, -1], s.agents_valid)
        assert not s.agents_past_valid[~s.agents_valid].any()
        assert np.all(s.agents_past[~s.agents_valid] == 0)
        assert not g.agents_future_valid[~s.agents_valid].any()
        assert np.all(g.agents_future[~g.agents_future_valid] == 0)
        assert np.all(g.ego_future[~g.ego_future_valid] == 0)
        for pts, valid in ((s.lanes, s.lanes_valid), (s.route_lanes, s.route_lanes_valid),
                           (s.crosswalks, s.crosswalks_valid)):
            assert np.all(valid == valid[:, :1])  # whole rows
            rows = valid[:, 0]
            assert np.all(np.diff(rows.astype(int)) <= 0)  # valid rows first
            assert np.all(pts[~rows] == 0)
        lane_pts = s.lanes[s.lanes_valid[:, 0], :, :2]
        assert np.all(np.linalg.norm(lane_pts, axis=-1) <= scene_features.MAP_RADIUS_M + 1e-3)
        route_pts = s.route_lanes[s.route_lanes_valid[:, 0], :, :2]
        assert np.all(np.linalg.norm(route_pts, axis=-1) <= scene_features.MAP_RADIUS_M + 1e-3)
        np.testing.assert_array_equal(s.lanes[..., 3:].sum(-1), s.lanes_valid.astype(float))
        assert s.lanes_valid[:, 0].sum() > 0
        spacing = np.linalg.norm(np.diff(lane_pts, axis=1), axis=-1)
        assert np.all(spacing <= spacing.max(axis=1, keepdims=True) + 1e-4)
        assert np.median(spacing.std(axis=1) / (spacing.mean(axis=1) + 1e-9)) < 0.05


def test_nuscenes_speed_limit_placeholder_ignored_waymo_read(real_samples):
    native = real_samples["waymo/" + NATIVE[0]][2][0]
    np.testing.assert_allclose(native.scene.speed_limit, 35 * scenario_arrays.MPH, rtol=1e-5)
    nuscenes = real_samples["nuscenes/sd_nuscenes_scene-0103.pkl"][2][0]
    assert nuscenes.scene.speed_limit == 15.0


def test_traffic_lights_carried():
    path = require(SCENARIONET_DIR / "waymo" / LIGHTS_19)
    raw = safe_pickle.load(path)
    lights = raw["dynamic_map_states"]
    assert len(lights) == 19
    t0 = raw["metadata"]["current_time_index"]
    column = {"LANE_STATE_GO": 0, "LANE_STATE_ARROW_GO": 0, "LANE_STATE_STOP": 2,
              "LANE_STATE_ARROW_STOP": 2, "LANE_STATE_CAUTION": 1}
    expected = {str(l["lane"]): column.get(l["state"]["object_state"][t0], 3)
                for l in lights.values()}
    for lane_types, count in ((scenario_format.DRIVABLE_LANE_TYPES, 16),
                              (scenario_format.DRIVABLE_LANE_TYPES + ("LANE_BIKE_LANE",), 19)):
        prep = sn.prepare_scenario(raw, lane_types=lane_types)
        got = {lane: int(prep.lanes.light_at[k, t0]) for k, lane in enumerate(prep.lanes.ids)
               if prep.lanes.light_at[k, t0] != 3}
        assert len(got) == count
        assert all(expected[lane] == col for lane, col in got.items())
    # In a sample, every lit lane row lies on the lane whose light it carries.
    prep = sn.prepare_scenario(raw)
    samples = sn.scenario_samples(prep, all_vehicles=True, build_paths=False)
    lit_rows = 0
    for window, sample in zip(sn.sample_windows(prep, all_vehicles=True)[0], samples):
        state = raw["tracks"][window.ego_id]["state"]
        yaw0 = float(state["heading"][t0])
        rear0 = state["position"][t0, :2] - REAR * np.array([np.cos(yaw0), np.sin(yaw0)])
        lanes = sample.scene.lanes
        for row in np.flatnonzero(sample.scene.lanes_valid[:, 0] & (lanes[:, 0, 6] == 0)):
            col = int(np.argmax(lanes[row, 0, 3:]))
            on = [lane for lane, c in expected.items() if c == col and np.min(np.linalg.norm(
                _world_to_ego(raw["map_features"][lane]["polyline"][:, :2], rear0, yaw0)
                - lanes[row, 0, :2], axis=-1)) < 0.3]
            assert on, (window, row)
            lit_rows += 1
    assert lit_rows > 0


def test_geometric_connectivity_recovers_native_links():
    root = require(SCENARIONET_DIR / "waymo")
    totals = np.zeros(3)
    for name in NATIVE:
        prep = sn.prepare_scenario(safe_pickle.load(require(root / name)), source=name)
        assert prep.lanes.recorded_connectivity
        truth = prep.lanes.successors
        rebuilt = geometric_successors(prep.lanes.polylines)
        score = connectivity.link_precision_recall(rebuilt, truth)
        print(f"{name}: geometric successors precision {score['precision']:.3f} recall "
              f"{score['recall']:.3f} ({score['true_positive']:.0f} of {score['truth']:.0f} "
              f"recorded, {score['predicted']:.0f} predicted)")
        assert score["precision"] >= 0.9 and score["recall"] >= 0.95, (name, score)
        totals += [score["true_positive"], score["predicted"], score["truth"]]
    print(f"all native: precision {totals[0] / totals[1]:.3f} recall {totals[0] / totals[2]:.3f}")


def test_recorded_successors_and_scores():
    succ = connectivity.recorded_successors(["1", "2", "3"], [[2, 99], [], [1]], [[], [], [2]])
    assert succ == [[1], [2], [0]]  # unknown id dropped, entry of 3 adds 2 -> 3
    score = connectivity.link_precision_recall([[1], [0], []], [[1], [2], []])
    assert score["precision"] == 0.5 and score["recall"] == 0.5
    with pytest.raises(ValueError, match="same lanes"):
        connectivity.link_precision_recall([[1]], [[1], []])


def test_real_history_only_file_gives_no_sample():
    path = require(SCENARIONET_DIR / "waymo" / HISTORY_ONLY)
    sd = sn.load_scenario(path)
    assert sd["length"] == 11
    assert sn.scenario_samples(sd, build_paths=False) == []
    _, reason = sn.sample_windows(sn.prepare_scenario(sd))
    assert "11 steps" in reason


def test_real_sample_with_paths():
    path = require(SCENARIONET_DIR / "waymo" / NATIVE[0])
    (sample,) = sn.scenario_samples(sn.load_scenario(path), source=str(path))
    s = sample.scene
    assert s.paths_valid[:, 0].any()
    first = s.paths[0, s.paths_valid[0]]
    assert np.linalg.norm(first[0, :2]) < 1.0  # starts at the ego
    assert np.all(np.linalg.norm(np.diff(first[:, :2], axis=0), axis=-1) < 0.11)


@pytest.mark.slow
def test_whole_shared_directory():
    root = require(SCENARIONET_DIR)
    began = time.perf_counter()
    samples, report = sn.load_scenarionet_dir(root, build_paths=True)
    seconds = time.perf_counter() - began
    print(report.summary().splitlines()[0], f"; {len(samples) / seconds:.1f} samples/s")
    assert not report.skipped
    assert len(report.empty) == 63  # 60 files without an SDC mark, 3 history-only files
    assert len(samples) == len(report.samples) > 50
    _, moving = sn.load_scenarionet_dir(root, all_vehicles=True, build_paths=False)
    print(f"all_vehicles, stride 1 s: {len(moving.samples)} samples")
    assert len(moving.samples) > len(samples) and len(moving.empty) == 3


def test_swapped_box_is_read_length_first():
    """ScenarioNet's nuScenes files give the recorded ego 1.73 m long and 4.08 m wide."""
    raw = synthetic()
    for key, value in (("length", 1.73), ("width", 4.08)):
        raw["tracks"]["ego"]["state"][key][:] = value
    prep = sn.prepare_scenario(raw)
    ego = prep.tracks.ids.index("ego")
    np.testing.assert_allclose(prep.tracks.size[ego], np.tile([4.08, 1.73], (raw["length"], 1)),
                               rtol=1e-6)
    mover = prep.tracks.ids.index("mover")
    np.testing.assert_allclose(prep.tracks.size[mover, 0], [4.5, 2.0])

"""SimScenario building (host side): frame, time axis, selection, truncation counts, world
reference paths extended along the lanes, stacking and validation; synthetic and shared scenes."""

import numpy as np
import pytest

from shared_data import SCENARIONET_DIR, require
from dtpp_jax.config import SceneConfig
from dtpp_jax.config_sim import VehicleConfig, WorldConfig
from dtpp_jax.data import scenario_arrays, scenario_format
from dtpp_jax.data import scenarionet as sn
from dtpp_jax.sim import world as W
from dtpp_jax.sim import world_builder, world_paths

H = SceneConfig().history_steps
YAW, SPEED = 0.4, 8.0
BASE = np.array([1234.6, -567.2])  # large-ish map coordinates, not whole metres
AHEAD = np.array([np.cos(YAW), np.sin(YAW)])
LEFT = np.array([-np.sin(YAW), np.cos(YAW)])


def _track(kind, xy, heading, velocity, valid, size=(4.5, 2.0)):
    steps = len(valid)
    return {"type": kind, "state": {
        "position": np.c_[xy, np.zeros(steps)], "heading": np.asarray(heading, float),
        "velocity": np.asarray(velocity, float), "valid": np.asarray(valid, bool),
        "length": np.full(steps, size[0]), "width": np.full(steps, size[1])}}


def _lane_line(s0, s1, offset=0.0, step=0.5):
    s = np.arange(s0, s1 + 1e-9, step)
    return BASE + s[:, None] * AHEAD + offset * LEFT


def synthetic_scenario(steps=101, parked=30, seed=0):
    """Ego (box centre) drives straight at SPEED along 'main' -> 'next' (heading YAW) from
    BASE at step 0; `parked` parked agents at random places; a cone; a crosswalk 40 m ahead; a
    red light on 'next'. 'main' (321 points, 0.5 m apart) leads into 'next' (341, 1 m) 60 m
    ahead of BASE; 'left' (301, 2 m) runs beside both."""
    t = np.arange(steps) * 0.1
    ego_xy = BASE + (SPEED * t)[:, None] * AHEAD
    tracks = {"ego": _track("VEHICLE", ego_xy, np.full(steps, YAW),
                            np.tile(SPEED * AHEAD, (steps, 1)), np.ones(steps, bool))}
    rng = np.random.default_rng(seed)
    for k in range(parked):
        xy = BASE + rng.uniform(-70, 120, 2)
        kind = ("VEHICLE", "PEDESTRIAN", "CYCLIST")[k % 3]
        tracks[f"p{k}"] = _track(kind, np.tile(xy, (steps, 1)), np.full(steps, 0.1 * k),
                                 np.zeros((steps, 2)), np.ones(steps, bool))
    tracks["far"] = _track("VEHICLE", np.tile(BASE + 900 * LEFT, (steps, 1)), np.zeros(steps),
                           np.zeros((steps, 2)), np.ones(steps, bool))
    tracks["cone"] = _track("TRAFFIC_CONE", np.tile(BASE + 30 * AHEAD + 6 * LEFT, (steps, 1)),
                            np.zeros(steps), np.zeros((steps, 2)), np.ones(steps, bool))
    lane = lambda line, **kw: {"type": "LANE_SURFACE_STREET", "polyline": line,  # noqa: E731
                               "entry_lanes": [], "exit_lanes": [], **kw}
    cross = BASE + 40 * AHEAD
    features = {
        "main": lane(_lane_line(-100, 60), speed_limit_mph=25.0),
        "next": lane(_lane_line(60, 400, step=1.0)),
        "left": lane(_lane_line(-100, 500, offset=3.5, step=2.0)),
        "distant": lane(_lane_line(-100, 500, offset=400.0, step=2.0)),
        "xwalk": {"type": "CROSSWALK", "polygon": np.array(
            [cross + a * AHEAD + b * LEFT for a, b in ((-2, -6), (2, -6), (2, 6), (-2, 6))])},
    }
    lights = {"next": {"type": "TRAFFIC_LIGHT", "lane": "next",
                       "state": {"object_state": ["LANE_STATE_STOP"] * steps},
                       "stop_point": np.r_[features["next"]["polyline"][0], 0.0]}}
    return {"id": f"synthetic{seed}", "version": "test", "length": steps, "tracks": tracks,
            "dynamic_map_states": lights, "map_features": features,
            "metadata": {"sdc_id": "ego", "dataset": "waymo", "ts": t}}


@pytest.fixture(scope="module")
def synthetic_world():
    return world_builder.sim_scenario_from_scenarionet(synthetic_scenario(), num_steps=60, t0=20)


def test_time_axis_frame_and_ego_log(synthetic_world):
    world = synthetic_world
    rear = BASE - scenario_format.REAR_AXLE_OFFSET_M * AHEAD + (SPEED * 2.0) * AHEAD  # rear axle at t0
    np.testing.assert_array_equal(world.origin, np.round(rear))
    assert int(world.t0_index) == H and int(world.history_available) == 20
    assert world.ego_log.shape == (H + 1 + 60, 7)
    # World step i is log step t0 - H + i: step 0 (log -1) does not exist, the rest does.
    np.testing.assert_array_equal(world.ego_valid, np.arange(H + 61) >= 1)
    np.testing.assert_allclose(world.ego_log[H, :2], rear - world.origin, atol=1e-4)
    np.testing.assert_allclose(world.ego_log[H, 2:5], [YAW, SPEED, 0.0], atol=1e-5)
    np.testing.assert_allclose(world.ego_center[H + 10, :2] - world.ego_log[H + 10, :2],
                               scenario_format.REAR_AXLE_OFFSET_M * AHEAD, atol=1e-4)
    assert np.all(world.ego_log[0] == 0.0)
    # A log shorter than the window: the steps past its end are invalid.
    short = world_builder.sim_scenario_from_scenarionet(synthetic_scenario(steps=50), num_steps=60, t0=20)
    np.testing.assert_array_equal(short.ego_valid, (np.arange(H + 61) >= 1)
                                  & (np.arange(H + 61) < H + 30))


def test_objects_selection_types_and_padding(synthetic_world):
    world = synthetic_world
    present = world.objects_present
    assert present.sum() == 31  # 30 parked + cone; the ego and the far car are not objects
    types = world.object_types[present]
    static = world.objects_static[present]
    assert static.sum() == 1 and np.all(types[static] == 0)
    np.testing.assert_array_equal(types[~static].sum(axis=1), 1.0)
    np.testing.assert_array_equal(types[~static].sum(axis=0), [10, 10, 10])
    assert np.all(world.objects[~present] == 0) and not world.objects_valid[~present].any()
    assert np.all(world.object_track[~present] == W.NO_LANE)
    np.testing.assert_array_equal(np.diff(world.object_track[present]) > 0, True)  # log order


def test_lanes_lights_successors_route(synthetic_world):
    world = synthetic_world
    present = world.lanes_valid[:, 0]
    assert present.sum() == 3  # 'distant' lies 400 m to the side
    counts = world.lanes_valid[present].sum(axis=1)
    np.testing.assert_array_equal(counts, [321, 341, 301])  # whole lanes, original points
    main, nxt = 0, 1
    np.testing.assert_allclose(world.lanes[main, :321, 2], YAW, atol=1e-5)
    np.testing.assert_array_equal(world.lane_successors[main, :1], [nxt])
    assert world.lane_on_route[main] and world.lane_on_route[nxt] and not world.lane_on_route[2]
    np.testing.assert_allclose(world.lane_speed_limit[main], 25.0 * scenario_arrays.MPH, rtol=1e-6)
    assert world.lane_speed_limit_valid[main] and not world.lane_speed_limit_valid[nxt]
    # Red on 'next' at every real step, unknown elsewhere and outside the log.
    np.testing.assert_array_equal(world.lane_lights[nxt, 1:, 2], True)
    np.testing.assert_array_equal(world.lane_lights[nxt, 0], [0, 0, 0, 1])
    np.testing.assert_array_equal(world.lane_lights[main, :, 3], True)
    assert world.crosswalks_valid[:, 0].sum() == 1


def test_truncation_is_counted_never_silent():
    cfg = WorldConfig(max_objects=5, max_lanes=2, lane_points=100, max_crosswalks=0,
                        route_points=50)
    world = world_builder.sim_scenario_from_scenarionet(synthetic_scenario(), num_steps=60, t0=20, cfg=cfg)
    report = W.truncation_report(world)
    # 31 objects (30 parked, 1 cone) within radius, 5 kept; 3 lanes near, the 2 the ego
    # drives on kept, both longer than 100 points (resampled); 1 crosswalk dropped; the route
    # runs 10 m back + 48 m driven + 50 m ahead = 108 m at 0.5 m = 217 points, 50 kept (108 m
    # sits on a sample boundary: float32 positions may give one point less).
    assert abs(report.pop("route_points") - 167) <= 1
    assert report == {"objects": 26, "lanes": 1, "lane_points": 2, "successors": 0,
                      "crosswalks": 1, "drivable_polygons": 0}  # no road edges: no corridors
    assert world.objects_present.sum() == 5 and world.lanes_valid[:, 0].sum() == 2
    # The nearest are the ones kept.
    full = world_builder.sim_scenario_from_scenarionet(synthetic_scenario(), num_steps=60, t0=20)
    ego = full.ego_center[full.ego_valid][:, None, :2]
    gap = np.where(full.objects_valid[:, full.ego_valid],
                   np.linalg.norm(full.objects[:, full.ego_valid, :2] - ego[None, :, 0], axis=-1),
                   np.inf).min(axis=1)
    nearest5 = set(full.object_track[np.argsort(gap)[:5]].tolist())
    assert set(world.object_track[world.objects_present].tolist()) == nearest5
    # A resampled lane keeps its ends.
    np.testing.assert_allclose(world.lanes[0, [0, 99], :2], full.lanes[0, [0, 320], :2],
                               atol=1e-4)
    assert W.truncation_report(W.stack_scenarios([world, world]))["objects"] == 52


def test_world_paths_start_at_ego_and_follow_the_lanes(synthetic_world):
    world = synthetic_world
    assert world.paths.shape == (3, 6000, 4)
    main_path = world.paths[0, world.paths_valid[0]]
    rear = world.ego_log[H]
    # Extended past the builder's 120 m along 'main' -> 'next', as far as 'next' goes (s = 400 m
    # from BASE; the rear axle at t0 is 2 s of driving minus the axle offset past BASE).
    assert 3000 < len(main_path) < 6000
    rear_s = 2.0 * SPEED - VehicleConfig().rear_axle_to_center
    np.testing.assert_allclose((main_path[-1, :2] - rear[:2]) @ AHEAD, 400.0 - rear_s, atol=1.0)
    np.testing.assert_allclose(main_path[0, :2], rear[:2], atol=0.05)
    # Beyond the join every sample lies on the lane centre line through the ego, heading YAW.
    rel = main_path[300:, :2] - rear[:2]
    lateral = rel @ LEFT
    np.testing.assert_allclose(lateral, 0.0, atol=0.05)
    np.testing.assert_allclose(main_path[300:-1, 2], YAW, atol=2e-3)
    along = rel @ AHEAD
    np.testing.assert_allclose(np.diff(along), 0.1, atol=2e-3)  # 0.1 m spacing kept


def test_expert_route_is_the_logged_rear_axle(synthetic_world):
    world = synthetic_world
    route = world.route[world.route_valid]
    driven = world.ego_log[world.ego_valid & (np.arange(len(world.ego_valid)) >= H)]
    # Every driven rear-axle position lies on the route; it starts 10 m behind t0.
    for point in driven[::10, :2]:
        assert np.min(np.linalg.norm(route - point, axis=1)) < 0.3
    np.testing.assert_allclose(route[0], driven[0, :2] - world_paths.ROUTE_BACK_M * AHEAD, atol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(np.diff(route, axis=0), axis=1), 0.5, atol=1e-3)


def test_stack_and_validate_errors(synthetic_world):
    other = world_builder.sim_scenario_from_scenarionet(synthetic_scenario(seed=1), num_steps=60, t0=20)
    batch = W.stack_scenarios([synthetic_world, other])
    assert batch.objects.shape == (2,) + synthetic_world.objects.shape
    batch.validate()
    longer = world_builder.sim_scenario_from_scenarionet(synthetic_scenario(), num_steps=61, t0=20)
    with pytest.raises(ValueError, match="ego_log"):
        W.stack_scenarios([synthetic_world, longer])
    with pytest.raises(ValueError, match="empty"):
        W.stack_scenarios([])
    bad = synthetic_world.replace(lanes=np.where(True, np.nan, synthetic_world.lanes))
    with pytest.raises(ValueError, match="'lanes' contains NaN"):
        bad.validate()
    with pytest.raises(ValueError, match=r"'objects_valid' has shape"):
        synthetic_world.replace(objects_valid=synthetic_world.objects_valid[:, :5]).validate()


def test_builder_errors_name_the_problem():
    scenario = synthetic_scenario()
    with pytest.raises(ValueError, match="ego track 'nobody' not found"):
        world_builder.sim_scenario_from_scenarionet(scenario, num_steps=10, ego_id="nobody")
    with pytest.raises(ValueError, match="t0=500"):
        world_builder.sim_scenario_from_scenarionet(scenario, num_steps=10, t0=500)
    scenario["tracks"]["ego"]["state"]["valid"][20] = False
    with pytest.raises(ValueError, match="not observed at step t0=20"):
        world_builder.sim_scenario_from_scenarionet(scenario, num_steps=10, t0=20)


# ------------------------------------------------------------------------- shared scenes

SHARED = ["waymo/sd_waymo_2a1e44d405a6833f.pkl", "waymo/sd_waymo_8a346109094cd5aa.pkl",
          "waymo/sd_waymo_2af8a17d6cee3f8.pkl", "nuscenes/sd_nuscenes_scene-0103.pkl"]


@pytest.mark.parametrize("name", SHARED)
def test_shared_scenes_fit_the_default_maxima(name):
    prep = sn.prepare_scenario(sn.load_scenario(require(SCENARIONET_DIR / name)), source=name)
    steps = 60 if name.startswith("waymo") else 150
    world = world_builder.sim_scenario_from_scenarionet(prep, num_steps=steps)
    report = W.truncation_report(world)
    assert report["objects"] == report["lanes"] == report["crosswalks"] == 0, report
    assert report["successors"] == report["route_points"] == 0, report
    # Traffic lights per step are the prepared scenario's, lane by lane.
    rows = np.flatnonzero(world.lanes_valid[:, 0])
    t0 = prep.current_index if prep.current_index is not None else H - 1
    log_steps = t0 - H + np.arange(world.lane_lights.shape[1])
    inside = (log_steps >= 0) & (log_steps < prep.steps)
    expected = prep.lanes.light_at[world.lane_index[rows]][:, log_steps[inside]]
    np.testing.assert_array_equal(np.argmax(world.lane_lights[rows][:, inside], axis=-1),
                                  expected)
    # Every path starts at the ego's rear axle at t0.
    first = world.paths[world.paths_valid[:, 0], 0, :2]
    assert len(first) >= 1
    np.testing.assert_allclose(first, np.broadcast_to(world.ego_log[H, :2], first.shape),
                               atol=0.5)


def _ref(rows):
    """ReferencePaths of polylines (each (M, 2)) at 0.1 m spacing, padded to 3 x 1500."""
    from dtpp_jax.data.paths import ReferencePaths

    out, valid = np.zeros((3, 1500, 4), np.float32), np.zeros((3, 1500), bool)
    for p, xy in enumerate(rows):
        out[p, : len(xy), :2], valid[p, : len(xy)] = xy, True
    cost = np.array([float(p) if p < len(rows) else np.inf for p in range(3)], np.float32)
    return ReferencePaths(paths=out, valid=valid, cost=cost,
                          length_m=(valid.sum(1) - 1).clip(0).astype(np.float32) * 0.1)


def test_paths_off_the_route_are_dropped_and_parallel_lanes_kept():
    from dtpp_jax.sim.world_paths import route_following_paths

    s = np.arange(0.0, 100.0, 0.1)
    straight = np.stack([s, np.zeros_like(s)], 1)
    beside = np.stack([s, np.full_like(s, 3.5)], 1)  # the next lane: a lane change
    turn = np.stack([np.minimum(s, 20.0), np.maximum(s - 20.0, 0.0)], 1)  # left at 20 m
    driven = np.stack([np.arange(0.0, 60.0, 2.0), np.zeros(30)], 1)  # the expert: straight
    kept = route_following_paths(_ref([turn, straight, beside]), driven, tolerance_m=4.5,
                                 check_m=80.0, spacing=0.1)
    np.testing.assert_array_equal(kept.valid.any(1), [True, True, False])
    np.testing.assert_allclose(kept.paths[0, kept.valid[0], :2], straight, atol=1e-5)
    np.testing.assert_allclose(kept.paths[1, kept.valid[1], :2], beside, atol=1e-5)
    assert kept.cost[2] == np.inf and kept.length_m[2] == 0 and not kept.paths[2].any()
    # Beyond the driven line's end nothing is checked: a short log keeps the turn.
    short = route_following_paths(_ref([turn, straight]), driven[:5], tolerance_m=4.5,
                                  check_m=80.0, spacing=0.1)
    np.testing.assert_array_equal(short.valid.any(1), [True, True, False])
    np.testing.assert_allclose(short.paths[0, short.valid[0], :2], turn, atol=1e-5)
    # No path follows, or the filter is off, or the expert stood still: all are kept.
    for args in ((driven + [0.0, 30.0], 4.5), (driven, 0.0), (driven[:1].repeat(5, 0), 4.5)):
        same = route_following_paths(_ref([turn, beside]), args[0], tolerance_m=args[1],
                                     check_m=80.0, spacing=0.1)
        np.testing.assert_array_equal(same.valid.any(1), [True, True, False])
        np.testing.assert_allclose(same.paths[0, same.valid[0], :2], turn, atol=1e-5)

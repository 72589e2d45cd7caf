"""Closed-loop simulation (sim.rollout.simulate) on small synthetic roads, lane paths of the
reactive agents (sim.agent_paths), and the CLI report (train.closed_loop) on shared scenes.

Road: two straight lanes along +x (y = 50 and y = 53.5, speed limit 40 mph); the ego drives
lane 0 with a logged speed profile; other vehicles move at constant speed along lane 0.
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shared_data import SCENARIONET_DIR, require
from dtpp_jax.config import Config
from dtpp_jax.config_sim import WorldConfig
from dtpp_jax.eval.planners import make_planner
from dtpp_jax.geometry import poses_from_frame
from dtpp_jax.sim import agent_paths, rollout, world as world_lib, world_builder

CFG = Config()
H = CFG.scene.history_steps
T0 = H - 1  # log step of t0: the first with a full 2 s history
STEPS = 50  # 5 s closed loop
WORLD_CFG = WorldConfig(max_objects=6, max_lanes=4, lane_points=400,
                                  max_crosswalks=1, path_samples=1500, route_points=400)
ROAD_Y, EGO_X0 = 50.0, 100.0


def _track(xy, speed, size=(4.5, 2.0)):
    steps = len(speed)
    return {"type": "VEHICLE", "state": {
        "position": np.c_[xy, np.zeros(steps)], "heading": np.zeros(steps),
        "velocity": np.stack([speed, np.zeros(steps)], axis=1), "valid": np.ones(steps, bool),
        "length": np.full(steps, size[0]), "width": np.full(steps, size[1])}}


def road_scenario(ego_speed, others=(), steps=T0 + 1 + STEPS + 5, name="road"):
    """ScenarioNet dict: ego speed profile fn(t) (m/s); others: (offset (m) ahead of the ego's
    box centre at t0, speed (m/s)) of cars on lane 0."""
    t = np.arange(steps) * 0.1
    speed = np.asarray(ego_speed(t), float)
    x = EGO_X0 + np.concatenate([[0.0], np.cumsum(speed[:-1] * 0.1)])
    tracks = {"ego": _track(np.stack([x, np.full(steps, ROAD_Y)], 1), speed, (4.9, 2.0))}
    for k, (offset, v) in enumerate(others):
        ox = x[T0] + offset + v * (t - T0 * 0.1)
        tracks[f"car{k}"] = _track(np.stack([ox, np.full(steps, ROAD_Y)], 1), np.full(steps, v))
    s = np.arange(-100.0, 600.0, 2.0)

    def lane(y):
        return {"type": "LANE_SURFACE_STREET", "entry_lanes": [], "exit_lanes": [],
                "polyline": np.stack([s, np.full_like(s, y)], 1), "speed_limit_mph": 40.0}
    return {"id": name, "version": "test", "length": steps, "tracks": tracks,
            "dynamic_map_states": {}, "map_features": {"main": lane(ROAD_Y),
                                                       "left": lane(ROAD_Y + 3.5)},
            "metadata": {"sdc_id": "ego", "dataset": "waymo", "ts": t}}


def make_world(scenario):
    return world_builder.sim_scenario_from_scenarionet(scenario, num_steps=STEPS, t0=T0,
                                                       cfg=WORLD_CFG)


TRACES = {"count": 0}


def _simulator(planner: str, reactive: bool):
    """A jitted single-scene simulate that counts its traces."""
    fn = make_planner(planner, cfg=CFG)

    def run(params, world, key, agents=None):
        TRACES["count"] += 1
        return rollout.simulate(fn, params, world, key, agents, num_steps=STEPS,
                                reactive=reactive, scene_cfg=CFG.scene, planner_cfg=CFG.planner)

    return jax.jit(run)


@pytest.fixture(scope="module")
def log_replay_nr():
    return _simulator("log_replay", reactive=False)


@pytest.fixture(scope="module")
def varying_world():
    return make_world(road_scenario(lambda t: 10.0 + 2.0 * np.sin(0.5 * t)))


def test_log_replay_follows_the_log_and_scores_high(log_replay_nr, varying_world):
    out = jax.device_get(log_replay_nr(None, varying_world, jax.random.PRNGKey(0)))
    assert out.ego.shape == (STEPS + 1, 6) and out.plan_first_pose.shape == (STEPS, 3)
    assert out.plans.shape == (STEPS // rollout.PLAN_EVERY, 80, 3)
    logged = np.asarray(varying_world.ego_log)[H:H + STEPS + 1, :2]
    np.testing.assert_allclose(out.expert[:, :2], logged, atol=1e-5)
    deviation = np.linalg.norm(out.ego[:, :2] - logged, axis=-1)
    assert deviation.max() < 1.0, deviation.max()
    assert np.abs(out.ego[:, 3] - np.asarray(varying_world.ego_log)[H:H + STEPS + 1, 3]).max() < 1.0
    assert float(out.score) >= 0.8
    for name in ("no_ego_at_fault_collisions", "drivable_area_compliance",
                 "ego_is_comfortable", "speed_limit_compliance"):
        assert bool(out.metrics[name].valid) and float(out.metrics[name].value) == 1.0, name
    # The stored plan of step 10 is the log 0.1 .. 8 s after it (world frame; log has 5 s + 0.5).
    np.testing.assert_allclose(out.plans[1, :40, :2],
                               np.asarray(varying_world.ego_log)[H + 11:H + 51, :2], atol=1e-3)


def test_constant_velocity_into_a_stopped_car_is_an_at_fault_collision(log_replay_nr):
    # The log brakes behind a car stopped 30 m ahead; constant velocity drives on at 10 m/s.
    stop = lambda t: np.maximum(10.0 - 2.5 * np.maximum(t - T0 * 0.1, 0.0), 0.0)  # noqa: E731
    world = make_world(road_scenario(stop, others=[(30.0, 0.0)]))
    run = _simulator("constant_velocity", reactive=False)
    out = jax.device_get(run(None, world, jax.random.PRNGKey(0)))
    assert float(out.metrics["no_ego_at_fault_collisions"].value) == 0.0
    assert float(out.score) == 0.0
    assert np.all(out.ego[:, 3] > 9.0)  # it never braked
    # And log replay (which stops) does not collide in the same world.
    safe = jax.device_get(log_replay_nr(None, world, jax.random.PRNGKey(0)))
    assert float(safe.metrics["no_ego_at_fault_collisions"].value) == 1.0


def test_reactive_idm_agent_behind_a_slower_ego_does_not_crash(log_replay_nr):
    # Ego at 5 m/s; a car 20 m behind (centre to centre) at 10 m/s.
    world = make_world(road_scenario(lambda t: np.full_like(t, 5.0),
                                     others=[(-20.0, 10.0)]))
    agents = agent_paths.reactive_agents(world, max_agents=4)
    assert agents.present.tolist() == [True, False, False, False] and bool(agents.on_lane[0])
    run = _simulator("log_replay", reactive=True)
    out = jax.device_get(run(None, world, jax.random.PRNGKey(0), agents))
    row = int(agents.rows[0])
    follower = out.objects[row]
    assert np.all(out.objects_valid[row])
    ego_rear = out.ego[:, 0] + 1.461 - 5.176 / 2
    gap = ego_rear - (follower[:, 0] + 4.5 / 2)
    assert gap.min() > 0.5, gap.min()  # kept clear of the ego
    assert follower[-1, 3] < 6.0  # slowed down from 10 m/s to about the ego's speed
    np.testing.assert_allclose(follower[:, 1], ROAD_Y - np.asarray(world.origin)[1], atol=1e-3)
    assert float(out.metrics["no_ego_at_fault_collisions"].value) == 1.0
    assert float(out.score) >= 0.8
    # Non-reactive: the logged follower drives into the ego (which is hit from behind, so the
    # collision is not the ego's fault).
    plain = jax.device_get(log_replay_nr(None, world, jax.random.PRNGKey(0)))
    logged_gap = ego_rear - (plain.objects[row, :, 0] + 4.5 / 2)
    assert logged_gap.min() < 0.0
    assert float(plain.metrics["no_ego_at_fault_collisions"].value) == 1.0
    assert float(plain.metrics["time_to_collision_within_bound"].value) == 1.0


def test_vmap_over_two_scenes_equals_each_alone(log_replay_nr, varying_world):
    other = make_world(road_scenario(lambda t: 6.0 + 0.5 * t, name="other"))
    batched = jax.jit(jax.vmap(functools.partial(
        rollout.simulate, make_planner("log_replay", cfg=CFG), num_steps=STEPS, reactive=False,
        scene_cfg=CFG.scene, planner_cfg=CFG.planner), in_axes=(None, 0, 0)))
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    both = jax.device_get(batched(None, world_lib.stack_scenarios([varying_world, other]), keys))
    for i, world in enumerate((varying_world, other)):
        alone = jax.device_get(log_replay_nr(None, world, keys[i]))
        np.testing.assert_allclose(both.ego[i], alone.ego, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(both.score[i], alone.score, atol=1e-6)
    assert not np.allclose(both.ego[0], both.ego[1])


def test_jit_compiles_once_for_new_data_of_the_same_shape(log_replay_nr, varying_world):
    log_replay_nr(None, varying_world, jax.random.PRNGKey(0))
    before = TRACES["count"]
    other = make_world(road_scenario(lambda t: 8.0 - 0.3 * t, name="slower"))
    out = log_replay_nr(None, other, jax.random.PRNGKey(3))
    assert TRACES["count"] == before
    assert np.isfinite(float(out.score))


def test_errors_name_the_problem(varying_world):
    fn = make_planner("constant_velocity", cfg=CFG)
    with pytest.raises(ValueError, match="num_steps=80 needs a SimScenario"):
        rollout.simulate(fn, None, varying_world, jax.random.PRNGKey(0), num_steps=80,
                         reactive=False)
    with pytest.raises(ValueError, match="reactive=True needs agents"):
        rollout.simulate(fn, None, varying_world, jax.random.PRNGKey(0), num_steps=10,
                         reactive=True)
    with pytest.raises(ValueError, match="unbatched"):
        agent_paths.reactive_agents(world_lib.stack_scenarios([varying_world]))


def test_filled_ego_log_extrapolates_at_constant_velocity(varying_world):
    poses, valid = jax.device_get(rollout.filled_ego_log(varying_world, 20))
    steps = np.asarray(varying_world.ego_log).shape[0]
    last = np.asarray(varying_world.ego_log)[-1]
    assert not valid[steps:].any() and valid[H:steps].all()
    expected = last[0] + last[3] * 0.1 * np.arange(1, 21)
    np.testing.assert_allclose(poses[steps:, 0], expected, rtol=1e-6)


def test_lane_paths_follow_the_straightest_successor():
    """A lane forks into a straight and a turning successor: the path takes the straight one;
    a car with no lane nearby keeps a straight path along its heading and its speed; a car
    parked beside the lane (outside its half width) is not pulled onto it."""
    straight = np.stack([np.arange(0.0, 200.0, 1.0), np.zeros(200)], 1)
    angle = np.linspace(0, np.pi / 2, 60)
    turn = np.stack([100 + 30 * np.sin(angle), 30 - 30 * np.cos(angle)], 1)
    feats = {"a": {"type": "LANE_SURFACE_STREET", "polyline": straight[:101],
                   "exit_lanes": ["turn", "b"], "entry_lanes": []},
             "turn": {"type": "LANE_SURFACE_STREET", "polyline": turn, "exit_lanes": [],
                      "entry_lanes": ["a"]},
             "b": {"type": "LANE_SURFACE_STREET", "polyline": straight[100:], "exit_lanes": [],
                   "entry_lanes": ["a"]}}
    steps = T0 + 12
    tracks = {"ego": _track(np.tile([20.0, 0.0], (steps, 1)), np.zeros(steps)),
              "on_lane": _track(np.tile([40.0, 0.5], (steps, 1)), np.zeros(steps)),
              "off_lane": _track(np.tile([60.0, 20.0], (steps, 1)), np.full(steps, 3.0)),
              "beside": _track(np.tile([80.0, 1.9], (steps, 1)), np.zeros(steps))}
    tracks["off_lane"]["state"]["heading"] = np.full(steps, 0.3)
    scenario = {"id": "fork", "version": "test", "length": steps, "tracks": tracks,
                "dynamic_map_states": {}, "map_features": feats,
                "metadata": {"sdc_id": "ego", "dataset": "waymo",
                             "ts": np.arange(steps) * 0.1}}
    world = world_builder.sim_scenario_from_scenarionet(scenario, num_steps=10, t0=T0,
                                                        cfg=WORLD_CFG)
    agents = agent_paths.reactive_agents(world, max_agents=4, samples=200, spacing=1.0)
    origin = np.asarray(world.origin)
    rows = {int(r): k for k, r in enumerate(agents.rows) if r >= 0}
    tracks_of = np.asarray(world.object_track)
    names = list(tracks)
    slot = {names[tracks_of[r]]: k for r, k in rows.items()}
    lane_path = agents.paths.points[slot["on_lane"]] + np.r_[origin, 0.0]
    assert bool(agents.on_lane[slot["on_lane"]]) and not bool(agents.on_lane[slot["off_lane"]])
    assert not bool(agents.on_lane[slot["beside"]])  # 1.9 m off a lane of half width 1.75
    beside = agents.paths.points[slot["beside"]] + np.r_[origin, 0.0]
    np.testing.assert_allclose(beside[:, 1], 1.9, atol=1e-3)  # stays where it is parked
    np.testing.assert_allclose(lane_path[:, 1], 0.0, atol=1e-4)  # stayed on the straight lanes
    np.testing.assert_allclose(lane_path[0, 0], 35.0, atol=1e-4)  # starts BACK_M behind
    np.testing.assert_allclose(np.diff(lane_path[:, 0]), 1.0, atol=1e-4)
    off = agents.paths.points[slot["off_lane"]] + np.r_[origin, 0.0]
    np.testing.assert_allclose(off[:, 2], 0.3, atol=1e-5)
    np.testing.assert_allclose(off[5, :2], [60.0, 20.0], atol=1e-3)  # 5 m in = the car
    assert np.isclose(agents.paths.speed_limit[slot["off_lane"]], 3.0)
    assert (agents.sample_lane[slot["off_lane"]] == -1).all()
    # The lanes end at x = 199: samples at x = 35 .. 199 lie on them.
    assert (agents.sample_lane[slot["on_lane"]] >= 0).sum() == 165


@pytest.mark.slow
def test_closed_loop_report_on_shared_scenes(tmp_path):
    data = require(SCENARIONET_DIR / "nuscenes")
    from train.closed_loop import closed_loop_report

    report = closed_loop_report(CFG, None, str(data), tmp_path, planners=("log_replay",),
                                reactive=False, batch_size=2, max_scenes=2, num_steps=40)
    summary = report["planners"]["log_replay"]["summary"]
    assert summary["scenes"] == 2 and 0.0 <= summary["CL-NR"] <= 1.0
    for scene in report["planners"]["log_replay"]["per_test"]:
        assert scene["max_deviation_from_log_m"] < 1.5
    assert (tmp_path / "closed_loop.json").exists() and (tmp_path / "rollouts.png").exists()


def _simulate_with(planner_fn, world, steps=STEPS):
    return jax.jit(lambda w: rollout.simulate(planner_fn, None, w, jax.random.PRNGKey(0),
                                              num_steps=steps, reactive=False,
                                              scene_cfg=CFG.scene,
                                              planner_cfg=CFG.planner))(world)


def test_a_planner_without_any_plan_brakes_to_a_stop_on_its_lane():
    from dtpp_jax.eval import planners

    def broken(params, inputs, key):  # never a usable plan (NaN): the safe plan takes over
        nan = jnp.full((80, 3), jnp.nan)
        return planners._guarded(nan, jnp.bool_(False), jnp.bool_(False), inputs.scene, cfg=CFG)

    world = make_world(road_scenario(lambda t: np.full_like(t, 8.0)))
    out = jax.tree_util.tree_map(np.asarray, _simulate_with(broken, world))
    assert int(out.fallback_steps) == STEPS and np.all(np.isfinite(out.ego))
    speed = out.ego[:, 3]
    # 8 m/s at 2 m/s^2 (through the tracker's lag): stopped before 5 s, never reversing.
    assert speed[0] == pytest.approx(8.0, abs=0.1) and speed[-1] < 0.3
    assert np.all(np.diff(speed) < 0.05) and np.all(speed > -0.05)
    np.testing.assert_allclose(out.ego[:, 1], out.ego[0, 1], atol=0.05)  # along its lane
    np.testing.assert_allclose(out.ego[:, 2], 0.0, atol=0.01)
    # 16 m of braking, plus up to 0.5 s at 8 m/s before the tracker's lags let it bite.
    assert 16.0 <= out.ego[-1, 0] - out.ego[0, 0] <= 16.0 + 8.0 * 0.5


def test_replayed_inputs_reproduce_the_planners_stored_plans():
    idm = make_planner("idm", cfg=CFG)
    world = make_world(road_scenario(lambda t: 10.0 + 2.0 * np.sin(0.5 * t), others=[(40.0, 6.0)]))
    out = jax.tree_util.tree_map(np.asarray, _simulate_with(idm, world))
    plan_jit = jax.jit(idm)  # one compile; eager IDM runs op by op
    for step in (0, 20, 40):
        inputs = rollout.replay_inputs(world, out, step, scene_cfg=CFG.scene,
                                       planner_cfg=CFG.planner)
        plan = plan_jit(None, inputs, jax.random.PRNGKey(step)).plan
        np.testing.assert_allclose(poses_from_frame(plan, out.ego[step, :3]),
                                   out.plans[step // rollout.PLAN_EVERY], atol=2e-3)
    assert rollout.departure_step(out, world) == int(np.argmax(np.sqrt(((
        out.ego[:-1, None, :2] - world.route[None, world.route_valid]) ** 2).sum(-1)).min(1)))

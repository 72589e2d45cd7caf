"""scene_at (per-step Scene rebuild in JAX) against the host-side cut_sample on shared scenes,
re-cut reference paths, reactive objects, one compilation, vmap equivalence."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shared_data import SCENARIONET_DIR, require
from dtpp_jax.config import SceneConfig
from dtpp_jax.config_sim import WorldConfig
from dtpp_jax.data import scenario_arrays, scene_features
from dtpp_jax.data import scenarionet as sn
from dtpp_jax.data.polylines import heading_and_curvature, resample_polyline
from dtpp_jax.geometry import wrap_angle
from dtpp_jax.scene import Scene
from dtpp_jax.sim import features as F
from dtpp_jax.sim import world as W
from dtpp_jax.sim import world_builder
from test_world import synthetic_scenario

H = SceneConfig().history_steps
STEPS = 60
WAYMO = "waymo/sd_waymo_2a1e44d405a6833f.pkl"  # native: lights, recorded links, 210 objects
LIGHTS = "waymo/sd_waymo_2af8a17d6cee3f8.pkl"  # converted, 14 traffic lights
NUSCENES = "nuscenes/sd_nuscenes_scene-0103.pkl"
TRACES = []


def _scene(world, step):
    TRACES.append(1)  # counts traces (compilations) of the jitted function below
    return F.scene_at(world, step, F.log_ego_history(world, step))


scene_jit = jax.jit(_scene)
scene_at_jit = jax.jit(F.scene_at)  # shared: one compilation per argument structure


def _np(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


@pytest.fixture(scope="module")
def synthetic_world():
    return world_builder.sim_scenario_from_scenarionet(synthetic_scenario(), num_steps=STEPS, t0=20)


def _shared(name):
    prep = sn.prepare_scenario(sn.load_scenario(require(SCENARIONET_DIR / name)), source=name)
    t0 = prep.current_index if prep.current_index is not None else H - 1
    # Route lanes are matched over t0 .. t0 + 80 like cut_sample's (window + lookahead).
    world = world_builder.sim_scenario_from_scenarionet(
        prep, num_steps=STEPS, cfg=WorldConfig(route_lookahead_steps=80 - STEPS))
    return prep, t0, world


@pytest.fixture(scope="module")
def waymo():
    return _shared(WAYMO)


def _host(prep, t0):
    return sn.cut_sample(prep, sn.Window(prep.sdc_id, t0), build_paths=True).scene


def _assert_rows_match(got, want, got_valid, want_valid, atol, what):
    """Same set of valid rows (C, Q, k): every wanted row equals exactly one got row; rows
    may swap only where their content ties (near-equal distances in float32 vs float64)."""
    got_rows, want_rows = got[got_valid[:, 0]], want[want_valid[:, 0]]
    assert len(got_rows) == len(want_rows), what
    if not len(want_rows):
        return
    gap = np.abs(want_rows[:, None] - got_rows[None]).max(axis=(2, 3))
    match = gap.argmin(axis=1)
    assert np.all(gap[np.arange(len(match)), match] < atol), (what, gap.min(axis=1).max())
    assert len(set(match.tolist())) == len(match), what
    moved = np.flatnonzero(match != np.arange(len(match)))
    near = np.linalg.norm(want_rows[:, :, :2], axis=-1).min(axis=1)
    for row in moved:  # a swap only between rows of (nearly) equal nearest distance
        assert abs(near[row] - near[match[row]]) < 1e-2, (what, row)


def _assert_scene_matches_host(scene, host, agents_atol=1e-3):
    np.testing.assert_allclose(scene.ego_past, host.ego_past, atol=1e-4)
    np.testing.assert_array_equal(scene.agents_valid, host.agents_valid)
    np.testing.assert_array_equal(scene.agents_past_valid, host.agents_past_valid)
    # Same agents in the same order: positions, heading, velocity, size, type.
    columns = [0, 1, 2, 3, 4, 6, 7, 8, 9, 10]
    np.testing.assert_allclose(scene.agents_past[..., columns], host.agents_past[..., columns],
                               atol=agents_atol)
    # Yaw rate: the host may difference forward into t + 1 (the future); compare the steps
    # whose previous step is observed (backward differences on both sides).
    backward = np.zeros_like(host.agents_past_valid)
    backward[:, 1:] = host.agents_past_valid[:, 1:] & host.agents_past_valid[:, :-1]
    np.testing.assert_allclose(scene.agents_past[..., 5][backward],
                               host.agents_past[..., 5][backward], atol=1e-3)
    _assert_rows_match(scene.lanes, host.lanes, scene.lanes_valid, host.lanes_valid, 1e-3,
                       "lanes")
    _assert_rows_match(scene.route_lanes, host.route_lanes, scene.route_lanes_valid,
                       host.route_lanes_valid, 1e-3, "route lanes")
    _assert_rows_match(scene.crosswalks, host.crosswalks, scene.crosswalks_valid,
                       host.crosswalks_valid, 1e-3, "crosswalks")
    np.testing.assert_allclose(scene.speed_limit, host.speed_limit, rtol=1e-6)


def test_matches_cut_sample_at_t0_waymo(waymo):
    prep, t0, world = waymo
    scene = _np(scene_jit(world, jnp.int32(0)))
    scene.validate(SceneConfig(), source="scene_at")
    host = _host(prep, t0)
    assert host.agents_valid.sum() == 20 and host.lanes_valid[:, 0].sum() == 40
    _assert_scene_matches_host(scene, host)
    # Lanes: here whole rows agree in place (no ties), light one-hot included.
    np.testing.assert_allclose(scene.lanes, host.lanes, atol=1e-3)
    # Paths: the world paths are built the same way (world frame), then extended.
    for p in range(3):
        n = int(host.paths_valid[p].sum()) - 2  # the last samples' yaw/curvature see the extension
        assert n > 500 and scene.paths_valid[p, :n].all()
        np.testing.assert_allclose(scene.paths[p, :n, :3], host.paths[p, :n, :3], atol=1e-3)


@pytest.mark.parametrize("name", [LIGHTS, NUSCENES])
def test_matches_cut_sample_at_t0_lights_and_nuscenes(name):
    prep, t0, world = _shared(name)
    scene = _np(scene_jit(world, jnp.int32(0)))
    host = _host(prep, t0)
    if name == LIGHTS:  # lit lanes (green / yellow / red) are among those compared
        assert np.any(host.lanes[host.lanes_valid][:, 3:6].sum(axis=-1) > 0)
    _assert_scene_matches_host(scene, host)


def test_moving_along_the_log_matches_a_host_cut_there(waymo):
    prep, t0, world = waymo
    scene = _np(scene_jit(world, jnp.int32(10)))
    host = _host(prep, t0 + 10)
    # The world route was matched from t0 on, the host's from t0 + 10: on this scene the ten
    # nearest route lanes are the same either way.
    _assert_scene_matches_host(scene, host)
    # The re-cut paths start at the ego (on its lane) and head its way.
    first = scene.paths[scene.paths_valid[:, 0], 0]
    assert np.min(np.linalg.norm(first[:, :2], axis=-1)) < 1.0
    assert np.min(np.abs(first[:, 2])) < 0.1


def test_recut_path_starts_at_ego_and_is_the_world_path_transformed(synthetic_world):
    world = synthetic_world
    for step in (0, 25):
        scene = _np(scene_jit(world, jnp.int32(step)))
        pose = np.asarray(F.log_ego_history(world, step))[-1, :3].astype(np.float64)
        for p in np.flatnonzero(world.paths_valid[:, 0]):
            path = world.paths[p][world.paths_valid[p]].astype(np.float64)
            k = int(np.argmin(np.linalg.norm(path[:, :2] - pose[:2], axis=1)))
            expected = path[k: k + 1500]
            c, s = np.cos(pose[2]), np.sin(pose[2])
            d = expected[:, :2] - pose[:2]
            local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)
            n = len(expected)
            assert scene.paths_valid[p, :n].all() and not scene.paths_valid[p, n:].any()
            np.testing.assert_allclose(scene.paths[p, :n, :2], local, atol=1e-3)
            np.testing.assert_allclose(scene.paths[p, :n, 2],
                                       wrap_angle(expected[:, 2] - pose[2]), atol=1e-4)
            np.testing.assert_allclose(scene.paths[p, :n, 3], expected[:, 3], atol=1e-6)
        best = scene.paths[0]
        assert np.linalg.norm(best[0, :2]) < 1.0 and abs(best[0, 2]) < 0.05


def test_path_recut_masks_past_the_end(synthetic_world):
    # Put the ego near the end of path 0: the samples beyond the world path are invalid.
    world = synthetic_world
    end = int(world.paths_valid[0].sum()) - 1
    pose = world.paths[0, end - 200, :3]
    history = np.tile(np.r_[pose, 5.0, 0.0], (H, 1)).astype(np.float32)
    scene = _np(scene_at_jit(world, jnp.int32(0), history))
    assert scene.paths_valid[0].sum() == 201
    assert np.all(scene.paths[0, 201:] == 0.0)
    np.testing.assert_allclose(scene.paths[0, 0, :2], 0.0, atol=1e-3)


def test_reactive_objects_are_used(synthetic_world):
    world = synthetic_world
    step = jnp.int32(5)
    logged = F.log_objects(world, step)
    history = F.log_ego_history(world, step)
    run = scene_at_jit
    base = _np(run(world, step, history, logged))
    assert base.agents_valid.sum() == 20
    # Moving the ego and every object by the same vector leaves the agents unchanged.
    shift = jnp.array([2.0, -1.0], jnp.float32)
    moved = logged.replace(states=logged.states.at[..., :2].add(shift[None, None]))
    scene = _np(run(world, step, history.at[:, :2].add(shift[None]), moved))
    np.testing.assert_allclose(scene.agents_past, base.agents_past, atol=1e-3)
    np.testing.assert_array_equal(scene.agents_past_valid, base.agents_past_valid)
    # Sending the nearest agent far away drops it: the others move up one row.
    nearest = int(np.argmin(np.where(
        np.asarray(logged.valid[:, -1]) & (np.asarray(world.object_types).sum(-1) > 0),
        np.linalg.norm(np.asarray(logged.states[:, -1, :2]) - np.asarray(history[-1, :2]), axis=-1),
        np.inf)))
    gone = logged.replace(states=logged.states.at[nearest, :, :2].add(5000.0))
    scene = _np(run(world, step, history, gone))
    np.testing.assert_allclose(scene.agents_past[:19], base.agents_past[1:], atol=1e-5)
    # Hiding every object at t removes all agents.
    hidden = logged.replace(valid=logged.valid.at[:, -1].set(False))
    assert not np.asarray(run(world, step, history, hidden).agents_valid).any()


def test_simulated_ego_history_layouts(synthetic_world):
    world = synthetic_world
    log = np.asarray(F.log_ego_history(world, jnp.int32(3)))
    five = np.concatenate([log[:, :3], log[:, 3:4], log[:, 5:6]], axis=1)
    run = scene_at_jit
    a = _np(run(world, jnp.int32(3), jnp.asarray(five)))
    row = np.asarray(F.ego_history_row(log[:, 0], log[:, 1], log[:, 2], log[:, 3], log[:, 5],
                                       jnp.zeros(H)))
    b = _np(run(world, jnp.int32(3), jnp.asarray(row)))
    np.testing.assert_allclose(a.ego_past, b.ego_past, atol=1e-6)
    np.testing.assert_allclose(a.ego_past[:, 3], SPEED_EXPECTED, atol=1e-4)
    np.testing.assert_allclose(a.ego_past[-1, :3], 0.0, atol=1e-5)
    with pytest.raises(ValueError, match=r"ego_history has shape \(21, 4\)"):
        F.scene_at(world, 0, jnp.zeros((H, 4)))


SPEED_EXPECTED = 8.0  # test_world's synthetic ego speed


def test_speed_limit_and_lights_follow_the_ego(synthetic_world):
    world = synthetic_world
    on_main = _np(scene_jit(world, jnp.int32(0)))
    np.testing.assert_allclose(on_main.speed_limit, 25 * scenario_arrays.MPH, rtol=1e-6)
    # 'next' (no limit recorded, red light) lies ahead: its lane rows carry red.
    red = on_main.lanes_valid[:, 0] & (on_main.lanes[:, 0, 5] == 1.0)
    assert red.sum() == 1
    late = _np(scene_jit(world, jnp.int32(STEPS)))  # the ego is on 'next' by now
    assert late.speed_limit == 15.0


def test_one_compilation_for_same_padded_sizes_and_vmap_matches(synthetic_world):
    other = world_builder.sim_scenario_from_scenarionet(synthetic_scenario(seed=3), num_steps=STEPS, t0=20)
    before = len(TRACES)
    a = scene_jit(synthetic_world, jnp.int32(4))
    b = scene_jit(other, jnp.int32(7))
    scene_jit(other, jnp.int32(9))
    assert len(TRACES) - before <= 1  # 0 when an earlier test compiled these shapes
    batch = W.stack_scenarios([synthetic_world, other])
    both = jax.jit(jax.vmap(_scene))(batch, jnp.array([4, 7], jnp.int32))
    for i, single in enumerate((a, b)):
        for name in Scene.__dataclass_fields__:
            np.testing.assert_allclose(np.asarray(getattr(both, name))[i],
                                       np.asarray(getattr(single, name)), atol=1e-5,
                                       err_msg=name)
    assert not np.allclose(np.asarray(a.agents_past), np.asarray(b.agents_past))


def test_nearest_k_orders_and_pads():
    index, chosen = F._nearest_k(jnp.array([5.0, 1.0, 3.0, 1.0]),
                                 jnp.array([True, True, False, True]), 6)
    np.testing.assert_array_equal(np.asarray(index)[:3], [1, 3, 0])
    np.testing.assert_array_equal(np.asarray(chosen), [True, True, True, False, False, False])


def test_resample_run_matches_host_resampling():
    rng = np.random.default_rng(1)
    points = np.cumsum(rng.uniform(0.2, 2.0, (40, 2)), axis=0)
    want_xy, want_heading = scene_features.resample(points[7:31], 50)
    xy, heading = F._resample_run(jnp.asarray(points, jnp.float32), 7, 31, 50)
    np.testing.assert_allclose(np.asarray(xy), want_xy, atol=1e-4)
    np.testing.assert_allclose(np.asarray(heading), want_heading, atol=1e-5)


def _looping_path():
    """(1, S, 4) world path east along y = 0 to x = 60, a left loop back west along y = 16,
    then down and east again along y = 0.4 (a path that runs past itself), and its mask."""
    def arc(cx, cy, r, a0, a1):
        a = np.linspace(a0, a1, 200)
        return np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], -1)

    pieces = [np.linspace((0.0, 0.0), (60.0, 0.0), 100), arc(60.0, 8.0, 8.0, -np.pi / 2, np.pi / 2),
              np.linspace((60.0, 16.0), (-10.0, 16.0), 100),
              arc(-10.0, 8.2, 7.8, np.pi / 2, 1.5 * np.pi),
              np.linspace((-10.0, 0.4), (100.0, 0.4), 100)]
    xy = resample_polyline(np.concatenate(pieces), 0.1)
    yaw, kappa = heading_and_curvature(xy, 0.1)
    paths = np.zeros((1, 4000, 4), np.float32)
    paths[0, :len(xy)] = np.concatenate([xy, yaw[:, None], kappa[:, None]], -1)
    return paths, np.arange(4000)[None] < len(xy)


def test_path_cut_stays_on_the_pass_the_ego_follows():
    paths, valid = _looping_path()
    world = W.SimScenario(**{name: None for name in W.SimScenario.__dataclass_fields__}).replace(
        paths=jnp.asarray(paths), paths_valid=jnp.asarray(valid))
    pose = jnp.array([20.0, 0.35, 0.0])  # on the first pass, nearer to the last one
    anywhere = int(F.path_cut_index(world, pose)[0])
    assert paths[0, anywhere, 0] == pytest.approx(20.0, abs=0.1)
    assert abs(paths[0, anywhere, 1] - 0.4) < 1e-3 and anywhere > 1000  # jumps to the last pass
    previous = jnp.array([190], jnp.int32)  # the last cut, at x = 19 on the first pass
    windowed = int(F.path_cut_index(world, pose, previous)[0])
    assert windowed == 200 and abs(paths[0, windowed, 1]) < 1e-3
    # The window bounds the search both ways, so an ego left behind keeps its cut in reach.
    back = int(F.path_cut_index(world, jnp.array([0.0, 0.0, 0.0]), previous)[0])
    assert back == 190 - F.CUT_BACK_SAMPLES

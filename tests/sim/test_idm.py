"""IDM agents: free road, car following, stopped leader, red stop line, removal, batching,
and the leader prefilter against the full search."""
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from dtpp_jax.sim import idm
from dtpp_jax.config_sim import IDMConfig

CFG = IDMConfig()
NO_REMOVAL = dataclasses.replace(CFG, removal_distance=1e4)  # long runs away from a parked ego
DT = 0.1
LENGTH, WIDTH = 4.5, 2.0
SAMPLES = 2000  # 200 m at 0.1 m; every test shares the shapes so the rollout compiles once
STEPS = 400
ARCLENGTH = jnp.arange(SAMPLES, dtype=jnp.float32) * 0.1
NO_RED = jnp.zeros((1, SAMPLES), bool)
NO_OBSTACLES = (jnp.zeros((2, 7), jnp.float32), jnp.zeros((2,), bool))


def _straight_paths(num_agents, y=0.0, limits=None, num_samples=SAMPLES, spacing=0.1):
    x = jnp.arange(num_samples, dtype=jnp.float32) * spacing
    row = jnp.stack([x, jnp.full_like(x, y), jnp.zeros_like(x)], axis=-1)
    return idm.AgentPaths(
        points=jnp.broadcast_to(row, (num_agents, num_samples, 3)),
        valid=jnp.ones((num_agents, num_samples), bool),
        length=jnp.full((num_agents,), LENGTH), width=jnp.full((num_agents,), WIDTH),
        speed_limit=jnp.zeros((num_agents,)) if limits is None else jnp.asarray(limits, jnp.float32))


def _agents(s, v):
    s, v = jnp.asarray(s, jnp.float32), jnp.asarray(v, jnp.float32)
    return idm.IDMAgents(s=s, v=v, active=jnp.ones(s.shape, bool))


def _ego(x=50.0, y=40.0):
    """A stopped ego box; off the road (40 m to the side) unless placed on it."""
    return jnp.array([x, y, 0.0, 0.0, 0.0, 5.176, 2.297], jnp.float32)


@functools.partial(jax.jit, static_argnames=("cfg",))
def _rollout(agents, paths, ego_box, stop_region, obstacles, cfg):
    def step(state, _):
        new = idm.idm_step(state, paths, ego_box, stop_region=stop_region,
                           obstacles=obstacles[0], obstacles_valid=obstacles[1], dt=DT, cfg=cfg)
        return new, new
    return jax.lax.scan(step, agents, None, length=STEPS)


def _run(agents, paths, ego_box, stop_region=NO_RED, obstacles=NO_OBSTACLES, cfg=CFG):
    """STEPS IDM steps; the same argument structure every time so the rollout compiles once."""
    return _rollout(agents, paths, ego_box, stop_region, obstacles, cfg=cfg)


def test_acceleration_formula_by_hand():
    v, v0, gap, v_lead = 6.0, 10.0, 20.0, 4.0
    s_star = 1.0 + 6.0 * 1.5 + 6.0 * 2.0 / (2 * np.sqrt(2.0))
    expected = 1.0 * (1 - (0.6) ** 4 - (s_star / (gap - LENGTH / 2)) ** 2)
    got = jax.jit(lambda *a: idm.idm_acceleration(*a, cfg=CFG))(v, v0, gap, v_lead, LENGTH)
    np.testing.assert_allclose(got, np.clip(expected, -2, 1), rtol=1e-5)


def test_free_road_accelerates_to_the_default_limit():
    final, history = _run(_agents([0.0], [0.0]), _straight_paths(1), _ego(), cfg=NO_REMOVAL)
    assert 9.6 < float(final.v[0]) <= 10.0
    assert np.all(np.diff(history.v[:, 0]) >= -1e-6)  # monotone, never above the limit
    assert np.max(np.diff(history.v[:, 0])) <= CFG.accel_range[1] * DT + 1e-6


def test_lane_speed_limit_is_the_target():
    final, _ = _run(_agents([0.0], [0.0]), _straight_paths(1, limits=[6.0]), _ego(), cfg=NO_REMOVAL)
    assert 5.8 < float(final.v[0]) <= 6.0


def test_stops_behind_a_stopped_ego_with_at_least_the_minimum_gap():
    ego = _ego(x=80.0, y=0.0)  # stopped ego on the road, its rear edge at 77.412
    final, history = _run(_agents([0.0], [10.0]), _straight_paths(1), ego)
    bumper_gap = (80.0 - 5.176 / 2) - (history.s[:, 0] + LENGTH / 2)
    assert float(final.v[0]) < 0.05
    assert np.min(bumper_gap) >= CFG.min_gap - 1e-3
    assert float(bumper_gap[-1]) < CFG.min_gap + 1.0


def test_stops_behind_a_stopped_obstacle_and_ignores_one_beside_the_path():
    obstacles = jnp.array([[60.0, 0.5, 0.3, 0.0, 0.0, 4.0, 2.0],   # on the path, skewed
                           [30.0, 4.0, 0.0, 0.0, 0.0, 4.0, 2.0]],  # next lane
                          jnp.float32)
    final, _ = _run(_agents([0.0], [8.0]), _straight_paths(1), _ego(),
                    obstacles=(obstacles, jnp.array([True, True])))
    assert float(final.v[0]) < 0.05
    assert 45.0 < float(final.s[0]) < 60.0 - 2.0 - LENGTH / 2


def test_follower_settles_at_the_idm_equilibrium_gap():
    # 0.2 m spacing: a 400 m path, so the leader never runs off the end of it.
    paths = _straight_paths(2, limits=[5.0, 10.0], spacing=0.2)
    final, _ = _run(_agents([30.0, 0.0], [5.0, 5.0]), paths,
                    _ego(), stop_region=jnp.zeros((2, SAMPLES), bool), cfg=NO_REMOVAL)
    v = 5.0
    equilibrium = (1.0 + v * 1.5) / np.sqrt(1 - (v / 10.0) ** 4)  # bumper gap
    bumper_gap = float(final.s[0] - final.s[1]) - LENGTH
    np.testing.assert_allclose(final.v, [5.0, 5.0], atol=0.05)
    # The measured gap is rounded down by up to one sample (0.2 m): the follower may sit back.
    assert -0.05 < bumper_gap - equilibrium < 0.25


def test_stops_at_a_red_stop_line_and_goes_when_green():
    red = ((ARCLENGTH >= 50.0) & (ARCLENGTH < 60.0))[None, :]
    paths = _straight_paths(1)
    stopped, _ = _run(_agents([0.0], [8.0]), paths, _ego(), stop_region=red)
    front = float(stopped.s[0]) + LENGTH / 2
    assert float(stopped.v[0]) < 0.05
    assert 50.0 - 3.0 < front <= 50.0 - CFG.min_gap + 1e-3
    released, _ = _run(stopped, paths, _ego())
    assert float(released.s[0]) > 60.0


def test_agents_far_from_the_ego_are_removed_and_stay_frozen():
    final, _ = _run(_agents([0.0, 150.0], [5.0, 5.0]), _straight_paths(2), _ego(0.0, 20.0),
                    stop_region=jnp.zeros((2, SAMPLES), bool))
    assert not bool(final.active[1]) and float(final.s[1]) == 150.0
    # The near one drives on until it too is more than 100 m away, then freezes.
    assert not bool(final.active[0]) and 95.0 < float(final.s[0]) < 101.0


def test_vmap_over_two_scenes_matches_single_runs():
    paths = _straight_paths(1)
    egos = jnp.stack([_ego(x=80.0, y=0.0), _ego()])
    agents = _agents(jnp.zeros((2, 1)), jnp.full((2, 1), 10.0))
    batched = jax.jit(jax.vmap(lambda a, e: _run(a, paths, e)[0]))(agents, egos)
    for i in range(2):
        single = _run(jax.tree_util.tree_map(lambda x: x[i], agents), paths, egos[i])[0]
        np.testing.assert_allclose(batched.s[i], single.s, rtol=1e-5)
    assert float(batched.s[0, 0]) < float(batched.s[1, 0])  # the one with the ego ahead stops


def test_initial_state_from_boxes_and_path_pose_extrapolation():
    paths = _straight_paths(1, y=1.0, num_samples=100)
    boxes = jnp.array([[3.0, 1.4, 0.0, 3.0, 4.0, LENGTH, WIDTH]], jnp.float32)
    agents = jax.jit(idm.agents_from_boxes)(boxes, jnp.array([True]), paths)
    np.testing.assert_allclose(agents.s, [3.0], atol=1e-5)
    np.testing.assert_allclose(agents.v, [5.0], atol=1e-5)
    beyond = jax.jit(idm.path_pose)(paths.points[0], paths.valid[0], 12.0)  # path ends at 9.9
    np.testing.assert_allclose(beyond, [12.0, 1.0, 0.0], atol=1e-5)


def _leaders(points, s, obstacles, candidates):
    """leader_on_path of one agent on `points` (S, 3) at s for obstacles (O, 7), all valid."""
    return jax.jit(functools.partial(idm.leader_on_path, cfg=CFG, candidates=candidates))(
        points, jnp.ones(points.shape[0], bool), s, WIDTH, obstacles,
        jnp.ones(obstacles.shape[0], bool), jnp.zeros(points.shape[0], bool))


def test_leader_prefilter_sees_past_a_queue_in_the_next_lane():
    # Twelve cars queue in the next lane (3.2 m to the left, some slightly skewed) between
    # the agent and its leader 60 m ahead: more than LEADER_CANDIDATES near the strip by
    # centre distance, none touching it; the prefilter must still find the leader.
    points = _straight_paths(1, num_samples=400, spacing=0.5).points[0]
    queue = [[8.0 + 4.5 * k, 3.2, 0.05 * (-1) ** k, 0.0, 0.0, 4.0, 1.9] for k in range(12)]
    leader = [[60.0, 0.3, 0.2, 3.0, 0.0, 4.5, 2.0]]
    obstacles = jnp.asarray(queue + leader, jnp.float32)
    assert obstacles.shape[0] > idm.LEADER_CANDIDATES
    full = _leaders(points, 2.0, obstacles, candidates=obstacles.shape[0])
    fast = _leaders(points, 2.0, obstacles, candidates=idm.LEADER_CANDIDATES)
    np.testing.assert_array_equal(fast, full)
    assert 50.0 < float(full[0]) < 60.0 and float(full[1]) > 2.5  # the leader, not "none"


def test_leader_prefilter_matches_the_full_search_on_random_traffic():
    rng = np.random.default_rng(3)
    s_curve = np.linspace(0.0, 150.0, 300)
    xy = np.c_[s_curve, 8.0 * np.sin(s_curve / 25.0)]
    yaw = np.arctan2(np.gradient(xy[:, 1]), np.gradient(xy[:, 0]))
    points = jnp.asarray(np.c_[xy, yaw], jnp.float32)
    fast_fn = jax.jit(jax.vmap(functools.partial(
        idm.leader_on_path, cfg=CFG, candidates=idm.LEADER_CANDIDATES),
        in_axes=(None, None, 0, None, 0, None, None)))
    full_fn = jax.jit(jax.vmap(functools.partial(idm.leader_on_path, cfg=CFG, candidates=10**6),
                               in_axes=(None, None, 0, None, 0, None, None)))
    trials, count = 64, 40
    along = rng.uniform(0.0, 150.0, (trials, count))
    index = np.clip(np.searchsorted(s_curve, along), 0, 299)
    # Mostly the neighbouring lanes (3.3 m either side), few cars in the agent's own lane:
    # the leader often lies behind many cars brushing past the strip.
    lateral = rng.choice([0.0, 3.3, -3.3], (trials, count), p=[0.04, 0.48, 0.48]) + rng.normal(
        0.0, 0.2, (trials, count))
    normal = np.c_[-np.sin(yaw), np.cos(yaw)][index]
    centre = xy[index] + lateral[..., None] * normal
    heading = yaw[index] + rng.normal(0.0, 0.15, (trials, count))
    boxes = np.concatenate([centre, heading[..., None], rng.uniform(0, 8, (trials, count, 2)),
                            np.full((trials, count, 1), 4.5), np.full((trials, count, 1), 2.0)],
                           axis=-1).astype(np.float32)
    args = (points, jnp.ones(300, bool), jnp.asarray(rng.uniform(0.0, 40.0, trials), jnp.float32),
            WIDTH, jnp.asarray(boxes), jnp.ones(count, bool), jnp.zeros(300, bool))
    fast, full = fast_fn(*args), full_fn(*args)
    np.testing.assert_array_equal(fast[0], full[0])  # the same leader at the same gap ...
    np.testing.assert_allclose(fast[1], full[1], rtol=1e-6, atol=1e-6)  # (speed: fused ulps)
    assert np.sum(np.asarray(full[0]) < CFG.no_leader_gap) > trials // 2  # leaders were found
    assert np.median(np.asarray(full[0])) > 30.0  # ... mostly far ahead


def test_leader_prefilter_ranks_blocking_cars_by_first_contact():
    # Twelve cars in the agent's own lane all block the strip, listed in shuffled order with
    # the nearest (the true leader) last: keeping any 8 touching cars (e.g. the first 8 by
    # index) would miss it; ranking by first contact along the path must not.
    points = _straight_paths(1, num_samples=400, spacing=0.5).points[0]
    ahead = np.array([150.0, 40.0, 120.0, 90.0, 60.0, 170.0, 80.0, 130.0, 110.0, 100.0, 160.0,
                      25.0])
    obstacles = jnp.asarray([[x, 0.2, 0.0, 1.0, 0.0, 4.5, 2.0] for x in ahead], jnp.float32)
    full = _leaders(points, 2.0, obstacles, candidates=obstacles.shape[0])
    fast = _leaders(points, 2.0, obstacles, candidates=idm.LEADER_CANDIDATES)
    np.testing.assert_array_equal(fast, full)
    # bumper gap to the car at x = 25 (agent front at s + half length): about 25 - 2.25 - 2 - 2.25
    assert 15.0 < float(full[0]) < 22.0

"""Planners behind one signature: batching, compilation, and behaviour on hand-made roads.

Scenes come from dtpp_jax.data.synthetic (a straight 3-lane road along +x, lanes at
y = -3.5, 0, 3.5, reference path 0 along y = 0) with hand-placed agents.
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import configs
from shared_data import NUPLAN_DIR
from dtpp_jax import model
from dtpp_jax import scene as scene_lib
from dtpp_jax.data.synthetic import synthetic_batch, synthetic_sample
from dtpp_jax.eval import baselines, planners
from dtpp_jax.planner.plan import plan as dtpp_plan
from dtpp_jax.sim.bicycle import rear_axle_to_center_box
from dtpp_jax.sim.geometry import boxes_overlap

CFG = configs.load("tiny")
BASE = baselines.BaselineConfig()
FRONT = BASE.vehicle.rear_axle_to_center + 0.5 * BASE.vehicle.length  # rear axle -> bumper
AGENT_LENGTH, AGENT_WIDTH = 4.5, 1.9
HISTORY = np.arange(-(CFG.scene.history_steps - 1), 1) * CFG.scene.dt

_IDM = jax.jit(lambda s: baselines.idm_plan(s, cfg=CFG))
_PDM = jax.jit(lambda s: baselines.pdm_closed_plan(s, cfg=CFG))


@functools.lru_cache(maxsize=None)
def _base_scene(num_lanes=3):
    return synthetic_sample(np.random.default_rng(0), num_agents=0, num_lanes=num_lanes).scene


def _road_scene(agents=(), speed=10.0, num_lanes=3, ego_velocity=None):
    """Ego at `speed` m/s on y = 0; agents: (x, y, vx, vy) box centres (ego frame), 4.5 x 1.9 m."""
    scene = _base_scene(num_lanes)
    ego = np.array(scene.ego_past)
    vx, vy = (speed, 0.0) if ego_velocity is None else ego_velocity
    ego[:, 0], ego[:, 1], ego[:, 3], ego[:, 4], ego[:, 5] = speed * HISTORY, 0.0, vx, vy, 0.0
    past = np.zeros_like(np.asarray(scene.agents_past))
    valid = np.zeros(past.shape[0], bool)
    for i, (x, y, ax, ay) in enumerate(agents):
        past[i, :, 0], past[i, :, 1] = x + ax * HISTORY, y + ay * HISTORY
        past[i, :, 2] = np.arctan2(ay, ax) if ax or ay else 0.0
        past[i, :, 3], past[i, :, 4] = ax, ay
        past[i, :, 6:9] = (AGENT_LENGTH, AGENT_WIDTH, 1.0)
        valid[i] = True
    return scene.replace(ego_past=ego, agents_past=past, agents_valid=valid,
                         agents_past_valid=np.repeat(valid[:, None], past.shape[1], axis=1)
                         ).validate(CFG.scene, source="test scene")


def _speeds(plan):
    """Speeds (80,) m/s from consecutive plan positions (the first from the origin)."""
    xy = np.concatenate([np.zeros((1, 2)), np.asarray(plan)[:, :2]])
    return np.linalg.norm(np.diff(xy, axis=0), axis=-1) / CFG.scene.dt


@functools.lru_cache(maxsize=None)
def _batched(name):
    """jit(vmap(planner)) over (inputs, keys), compiled once per name for the whole module."""
    return jax.jit(jax.vmap(planners.make_planner(name, cfg=CFG), in_axes=(None, 0, 0)))


def _inputs(seed):
    batch = scene_lib.stack(synthetic_batch(seed, 2))
    return planners.PlannerInput(scene=batch.scene, expert=batch.truth.ego_future,
                                 expert_valid=batch.truth.ego_future_valid)


@pytest.fixture(scope="module")
def params():
    return model.init_params(jax.random.PRNGKey(0), CFG)


# ------------------------------------------------------------------ the common signature

# The no-pruning tree compiles as slowly as dtpp; tpp is also compiled (and checked for
# batching and recompilation) by test_tpp_plans_with_the_fixed_weights.
_SLOW_TREES = ("dtpp_no_prune", "tpp")


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in _SLOW_TREES
                                  else n for n in planners.PLANNERS])
def test_every_planner_is_batched_finite_and_compiles_once(name, params):
    planner = _batched(name)
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    first = planner(params, _inputs(0), keys)
    second = planner(params, _inputs(1), keys)
    for result in (first, second):
        assert result.plan.shape == (2, 80, 3) and result.plan.dtype == jnp.float32
        assert result.valid.shape == (2,) and result.valid.dtype == jnp.bool_
        assert np.all(np.isfinite(result.plan))
        assert np.all(result.valid)  # synthetic scenes have a usable path and tree
    assert planner._cache_size() == 1  # (other tests may have called it: same shapes)
    # Different scenes give different plans (the planner reads its input).
    assert not np.allclose(first.plan, second.plan)


def test_planners_on_real_nuplan_scenes(params, nuplan_files):
    from dtpp_jax.data.nuplan import load_nuplan_npz

    samples = [load_nuplan_npz(path).sample for path in nuplan_files[:2]]
    if len(samples) < 2:
        pytest.skip(f"need 2 nuPlan feature files in {NUPLAN_DIR}, found {len(samples)}")
    batch = scene_lib.stack(samples)
    inputs = planners.PlannerInput(scene=batch.scene, expert=batch.truth.ego_future,
                                   expert_valid=batch.truth.ego_future_valid)
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    for name in ("dtpp", "idm", "pdm_closed"):  # compiled already for synthetic batches
        result = _batched(name)(params, inputs, keys)
        assert np.all(np.isfinite(result.plan)) and np.all(result.valid), name
        # Plans start at the ego and move forward (these logs drive forward).
        assert np.all(np.abs(result.plan[:, 0, :2]) < 2.0) and np.all(result.plan[:, -1, 0] > 0)


def test_unknown_planner_name_lists_the_known_ones():
    with pytest.raises(ValueError, match="unknown planner 'dtp'.*dtpp, dtpp_no_prune, tpp.*"
                                         "pdm_closed, log_replay"):
        planners.make_planner("dtp", cfg=CFG)


# ------------------------------------------------------------------ simple planners

def test_constant_velocity_is_exact_on_a_hand_made_scene():
    scene = _road_scene(speed=5.0, ego_velocity=(3.0, 4.0))  # |v| = 5 m/s
    inputs = planners.PlannerInput(scene=scene, expert=np.zeros((80, 3), np.float32),
                                   expert_valid=np.zeros(80, bool))
    result = jax.jit(planners.make_planner("constant_velocity", cfg=CFG))(None, inputs, None)
    t = np.arange(1, 81) * 0.1
    np.testing.assert_allclose(result.plan[:, 0], 5.0 * t, rtol=1e-6)
    np.testing.assert_array_equal(result.plan[:, 1:], 0.0)
    assert bool(result.valid)


def test_log_replay_returns_the_expert_and_its_validity():
    sample = synthetic_sample(np.random.default_rng(4))
    replay = jax.jit(planners.make_planner("log_replay", cfg=CFG))
    expert_valid = np.ones(80, bool)
    inputs = planners.PlannerInput(scene=sample.scene, expert=sample.truth.ego_future,
                                   expert_valid=expert_valid)
    result = replay(None, inputs, None)
    np.testing.assert_array_equal(result.plan, sample.truth.ego_future)
    assert bool(result.valid)
    expert_valid[60:] = False
    assert not bool(replay(None, inputs.replace(expert_valid=expert_valid), None).valid)


def test_baselines_fall_back_to_constant_velocity_without_a_path(params):
    inputs = _inputs(0)
    scenes = inputs.scene.replace(paths_valid=np.zeros_like(np.asarray(inputs.scene.paths_valid)))
    expected = jax.vmap(lambda s: planners.constant_velocity_plan(s, cfg=CFG))(scenes)
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    for name in ("idm", "pdm_closed"):
        result = _batched(name)(params, inputs.replace(scene=scenes), keys)  # (cached trace)
        assert not np.any(result.valid), name
        np.testing.assert_allclose(result.plan, expected, rtol=1e-6, err_msg=name)


# ------------------------------------------------------------------ path helpers

def test_path_pose_and_projection_invert_each_other_on_an_arc():
    radius, spacing = 40.0, CFG.planner.path_spacing
    s = np.arange(CFG.scene.path_samples) * spacing
    yaw = s / radius
    path = np.stack([radius * np.sin(yaw), radius * (1 - np.cos(yaw)), yaw, 1 / radius + 0 * s],
                    axis=-1).astype(np.float32)
    path, valid = jnp.asarray(path), jnp.asarray(s <= 60.0)
    stations = jnp.asarray([0.05, 12.34, 40.0, 59.9], jnp.float32)
    offsets = jnp.asarray([0.0, 1.0, -1.5, 0.7], jnp.float32)
    pose_at = jax.jit(jax.vmap(lambda q: baselines.path_pose(path, valid, q, spacing=spacing)))
    pose = pose_at(stations)
    np.testing.assert_allclose(pose[:, 2], stations / radius, atol=1e-4)
    np.testing.assert_allclose(np.hypot(pose[:, 0], pose[:, 1] - radius), radius, atol=1e-3)
    points = pose[:, :2] + offsets[:, None] * np.stack([-np.sin(pose[:, 2]),
                                                        np.cos(pose[:, 2])], axis=-1)
    station, lateral, _ = jax.jit(functools.partial(baselines.project_on_path, spacing=spacing))(
        points, path, valid)
    np.testing.assert_allclose(station, stations, atol=0.02)
    np.testing.assert_allclose(lateral, offsets, atol=0.02)
    # Past the valid end the pose continues straight along the last segment.
    end, beyond = pose_at(jnp.asarray([60.0, 70.0]))
    np.testing.assert_allclose(end, path[600, :3], atol=1e-5)
    np.testing.assert_allclose(np.hypot(*(beyond[:2] - end[:2])), 10.0, atol=1e-3)
    np.testing.assert_allclose(beyond[2], end[2], atol=1e-6)


# ------------------------------------------------------------------ IDM

def test_idm_accelerates_towards_the_limit_on_a_free_road():
    plan, valid = _IDM(_road_scene(speed=8.0))
    speeds = _speeds(plan)
    assert bool(valid)
    assert np.all(np.diff(speeds) > -1e-3)  # never brakes
    assert speeds[-1] > 12.0 and speeds.max() <= 15.0 + 1e-3
    np.testing.assert_allclose(plan[:, 1:], 0.0, atol=1e-5)  # stays on the straight path


def test_idm_stops_behind_a_stopped_car_and_ignores_the_next_lane():
    car_x = 40.0
    plan, _ = _IDM(_road_scene([(car_x, 0.0, 0.0, 0.0)], speed=10.0))
    gaps = car_x - 0.5 * AGENT_LENGTH - (np.asarray(plan[:, 0]) + FRONT)
    assert gaps.min() >= BASE.idm.min_gap - 0.05
    assert _speeds(plan)[-10:].max() < 0.5  # (IDM creeps up to s0 asymptotically)
    assert gaps[-1] < BASE.idm.min_gap + 1.0  # it did close up, not stop far away
    # The same car in the adjacent lane is not a leader: the plan equals the free-road one.
    beside, _ = _IDM(_road_scene([(car_x, 3.5, 0.0, 0.0)], speed=10.0))
    free, _ = _IDM(_road_scene(speed=10.0))
    np.testing.assert_allclose(beside, free, atol=1e-5)


# ------------------------------------------------------------------ PDM-Closed

def _chosen(result):
    best = int(result.best)
    np.testing.assert_array_equal(result.plan, result.proposals[best])
    return best


def _offset_of(index):
    return BASE.lateral_offsets[index // len(BASE.speed_fractions)]


def test_pdm_takes_the_free_offset_past_a_car_sticking_into_the_lane():
    car_x = 30.0
    result = _PDM(_road_scene([(car_x, 1.9, 0.0, 0.0)], speed=10.0))
    best = _chosen(result)
    assert _offset_of(best) == -1.0
    assert BASE.speed_fractions[best % len(BASE.speed_fractions)] == 1.0
    assert not bool(result.at_fault_collision[best])
    passing = np.argmin(np.abs(np.asarray(result.plan[:, 0]) - car_x))
    np.testing.assert_allclose(result.plan[passing, 1], -1.0, atol=0.05)
    assert result.plan[-1, 0] > car_x + 20.0  # drove past it


def test_pdm_slows_down_behind_a_car_blocking_the_lane():
    car_x = 30.0
    result = _PDM(_road_scene([(car_x, 0.0, 0.0, 0.0)], speed=10.0))
    free = _PDM(_road_scene(speed=10.0))
    best = _chosen(result)
    assert not bool(result.at_fault_collision[best])
    assert result.plan[-1, 0] + FRONT < car_x - 0.5 * AGENT_LENGTH  # stopped behind it
    assert result.plan[-1, 0] < free.plan[-1, 0] - 30.0
    ego = rear_axle_to_center_box(result.plan)
    car = jnp.asarray([car_x, 0.0, 0.0, AGENT_LENGTH, AGENT_WIDTH])
    assert not np.any(jax.vmap(lambda box: boxes_overlap(box, car))(ego))


def test_pdm_never_picks_a_colliding_proposal_when_a_safe_one_exists():
    # A car crossing the road at x = 25 m: fast proposals meet it, slow ones do not.
    crossing = _road_scene([(25.0, -12.0, 0.0, 4.0)], speed=10.0)
    scenes = [crossing] + [s.scene for s in synthetic_batch(7, 6)]
    mixed = 0
    for scene in scenes:
        result = _PDM(scene)
        collides = np.asarray(result.at_fault_collision)
        mixed += int(collides.any() and not collides.all())
        if not collides.all():
            assert not collides[int(result.best)]
        assert result.scores[int(result.best)] == result.scores.max()
    assert mixed >= 1  # the check above was exercised


def test_pdm_marks_offsets_off_a_single_lane_road_as_not_drivable():
    result = _PDM(_road_scene(speed=10.0, num_lanes=1))
    # Corners stay within 1.75 + 0.3 m of the only centreline iff |y| <= 2.05 - 2.297 / 2.
    reach = np.abs(np.asarray(result.proposals[:, :BASE.score_steps, 1])).max(axis=1)
    lanes = len(BASE.speed_fractions)
    assert np.all(reach[:lanes] < 1e-3) and np.all(result.drivable[:lanes])
    assert np.all(reach[lanes:] > 0.0)  # offsets blend in, slow ones may not get far
    np.testing.assert_array_equal(result.drivable[reach > 0.95], False)
    np.testing.assert_array_equal(result.drivable[reach < 0.85], True)
    assert np.sum(reach > 0.95) >= 4  # the faster offset proposals leave the road
    np.testing.assert_array_equal(result.scores[~np.asarray(result.drivable)], 0.0)
    assert _offset_of(_chosen(result)) == 0.0


def test_scoring_pieces_on_hand_made_boxes():
    scene = _road_scene([(0.0, 0.0, 0.0, 0.0)], speed=0.0)  # a stopped car at the origin
    forecast = jax.jit(lambda s: baselines.forecast_agents(s, 80, cfg=CFG))(scene)
    collision = jax.jit(baselines.at_fault_collision)
    ttc = jax.jit(functools.partial(baselines.ttc_within_bound, cfg=CFG))
    comfortable = jax.jit(functools.partial(baselines.comfortable, dt=0.1))
    ego = jnp.tile(jnp.asarray([[-2.0, 0.0, 0.0, 5.176, 2.297]]), (3, 1))  # car 2 m ahead
    moving = jnp.full((3,), 2.0)
    assert bool(collision(ego, moving, forecast))
    assert not bool(collision(ego, jnp.zeros(3), forecast))  # ego stopped
    hit_from_behind = ego.at[:, 0].set(3.0)  # still overlapping, the car 3 m behind the ego
    assert bool(boxes_overlap(hit_from_behind[0], forecast.boxes[1, 0]))
    assert not bool(collision(hit_from_behind, moving, forecast))
    # Time to collision: 10 m/s towards the stopped car with a 4 m gap -> 0.4 s < 0.95 s.
    approach = ego.at[:, 0].set(-(4.0 + 0.5 * 5.176 + 0.5 * AGENT_LENGTH))
    fast, slow = jnp.full((3,), 10.0), jnp.full((3,), 2.0)
    assert not bool(ttc(approach, fast, forecast))
    assert bool(ttc(approach, slow, forecast))
    accel = jnp.zeros(40)
    assert bool(comfortable(accel))
    assert not bool(comfortable(accel.at[10].set(-4.5)))
    assert not bool(comfortable(jnp.linspace(0.0, 2.0, 40) * (jnp.arange(40) % 2)))  # jerk


# ------------------------------------------------------------------ TPP

def test_tpp_plans_with_the_fixed_weights(params):
    weights = planners.tpp_cost_weights(cfg=CFG.model)
    assert weights.shape == (model.num_cost_weights(cfg=CFG.model),)
    np.testing.assert_array_equal(weights[:4], planners.TPP_EGO_WEIGHTS)
    assert float(weights[-1]) == planners.TPP_COLLISION_WEIGHT  # tiny learns its collision weight
    np.testing.assert_array_equal(weights[4:-1], 0.0)
    inputs = _inputs(0)
    tpp_planner = jax.vmap(planners.make_planner("tpp", cfg=CFG), in_axes=(None, 0, 0))
    tree = jax.vmap(lambda s, w: dtpp_plan(params, s, cfg=CFG, prune=False, weights_override=w),
                    in_axes=(0, None))

    @jax.jit  # one compilation for both (the no-pruning tree compiles slowly)
    def both(inputs, keys, w):
        return tpp_planner(params, inputs, keys), tree(inputs.scene, w)

    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    tpp, fixed = both(inputs, keys, weights)
    np.testing.assert_array_equal(tpp.plan, fixed.plan)
    assert bool(np.all(tpp.valid)) and tpp.plan.shape == (2, 80, 3)
    np.testing.assert_array_equal(fixed.tree.second_aux.cost.weights,
                                  np.broadcast_to(weights, (2, weights.shape[0])))
    # The weights are really used: more weight on progress changes the branch scores (and
    # the tpp planner ignores the argument).
    tpp_again, progress_heavy = both(inputs, keys, weights.at[0].set(5.0))
    np.testing.assert_array_equal(tpp_again.plan, tpp.plan)
    valid = np.asarray(fixed.tree.second_stage.valid)
    assert not np.allclose(np.asarray(progress_heavy.tree.second_scores)[valid],
                           np.asarray(fixed.tree.second_scores)[valid])
    assert both._cache_size() == 1

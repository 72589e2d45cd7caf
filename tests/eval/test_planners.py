"""Planners behind one signature: batching, compilation, simple planners on hand-made roads
(the IDM and PDM-Closed baselines' behaviour: tests/eval/test_baselines.py).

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
from dtpp_jax.eval import planners
from dtpp_jax.planner.interface import PlannerInput
from dtpp_jax.planner.plan import plan as dtpp_plan

CFG = configs.load("tiny")
AGENT_LENGTH, AGENT_WIDTH = 4.5, 1.9
HISTORY = np.arange(-(CFG.scene.history_steps - 1), 1) * CFG.scene.dt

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


@functools.lru_cache(maxsize=None)
def _batched(name):
    """jit(vmap(planner)) over (inputs, keys), compiled once per name for the whole module."""
    return jax.jit(jax.vmap(planners.make_planner(name, cfg=CFG), in_axes=(None, 0, 0)))


def _inputs(seed):
    batch = scene_lib.stack(synthetic_batch(seed, 2))
    return PlannerInput(scene=batch.scene, expert=batch.truth.ego_future,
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
    inputs = PlannerInput(scene=batch.scene, expert=batch.truth.ego_future,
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
    inputs = PlannerInput(scene=scene, expert=np.zeros((80, 3), np.float32),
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
    inputs = PlannerInput(scene=sample.scene, expert=sample.truth.ego_future,
                                   expert_valid=expert_valid)
    result = replay(None, inputs, None)
    np.testing.assert_array_equal(result.plan, sample.truth.ego_future)
    assert bool(result.valid)
    expert_valid[60:] = False
    assert not bool(replay(None, inputs.replace(expert_valid=expert_valid), None).valid)


def test_baselines_brake_straight_ahead_without_a_path(params):
    inputs = _inputs(0)
    scenes = inputs.scene.replace(paths_valid=np.zeros_like(np.asarray(inputs.scene.paths_valid)))
    # The safe plan: constant deceleration to a stop along the heading (closed form).
    speed = np.hypot(np.asarray(scenes.ego_past)[:, -1, 3], np.asarray(scenes.ego_past)[:, -1, 4])
    t = np.arange(1, 81) * CFG.scene.dt
    decel = CFG.planner.fallback_decel
    braking = np.minimum(t[None], speed[:, None] / decel)
    expected = np.zeros((len(speed), 80, 3), np.float32)
    expected[..., 0] = speed[:, None] * braking - 0.5 * decel * braking ** 2
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    for name in ("idm", "pdm_closed"):
        result = _batched(name)(params, inputs.replace(scene=scenes), keys)  # (cached trace)
        assert not np.any(result.valid), name
        np.testing.assert_allclose(result.plan, expected, rtol=1e-6, err_msg=name)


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

"""The pieces composed as the lead's closed loop will: one lax.scan of tracker + bicycle +
IDM, then the metrics on the recorded rollout (reactive agent behind a braking ego)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rollout_builders as rb
from dtpp_jax.sim import bicycle, idm, scores, tracker
from dtpp_jax.sim.metrics import VEHICLE, Rollout
from dtpp_jax.config_sim import SimConfig

CFG = SimConfig()


def _stop_reference(state):
    """Lane 0 (y = 0) at 8 m/s until x = 20, then a 2 m/s^2 stop at x ~ 36."""
    t = jnp.arange(31, dtype=jnp.float32) * 0.1
    speed0 = jnp.minimum(8.0, jnp.sqrt(2.0 * 2.0 * jnp.maximum(36.0 - state.x, 0.0)))
    travelled = jnp.where(t < speed0 / 2.0, speed0 * t - t * t, speed0 ** 2 / 4.0)
    return jnp.stack([state.x + travelled, jnp.zeros_like(t), jnp.zeros_like(t)], axis=-1)


def _closed_loop(ego0, agents0, paths):
    def step(carry, _):
        ego, agents = carry
        ego_box = bicycle.center_box(ego, cfg=CFG.vehicle)
        ego_obstacle = jnp.concatenate([ego_box[:3], ego.v * jnp.stack([jnp.cos(ego.yaw), jnp.sin(ego.yaw)]),
                                        ego_box[3:]])
        rows = (bicycle.metric_row(ego), idm.agent_boxes(agents, paths))
        new_agents = idm.idm_step(agents, paths, ego_obstacle, dt=0.1, cfg=CFG.idm)
        new_ego = tracker.track_step(ego, _stop_reference(ego), 0.1, cfg=CFG)
        return (new_ego, new_agents), rows
    _, (ego_rows, agent_rows) = jax.lax.scan(step, (ego0, agents0), None, length=rb.T)
    return ego_rows, jnp.swapaxes(agent_rows, 0, 1)


@pytest.mark.slow
def test_idm_agent_stops_behind_a_braking_ego_and_the_rollout_scores():
    x = jnp.arange(1500, dtype=jnp.float32) * 0.1 - 50.0
    paths = idm.AgentPaths(points=jnp.stack([x, jnp.zeros_like(x), jnp.zeros_like(x)], -1)[None],
                           valid=jnp.ones((1, 1500), bool), length=jnp.array([4.5]),
                           width=jnp.array([2.0]), speed_limit=jnp.array([10.0]))
    ego0 = bicycle.initial_state(jnp.array([0.0, 0.0]), 0.0, 0.0, 8.0)
    agents0 = idm.IDMAgents(s=jnp.array([[35.0], [30.0]]), v=jnp.full((2, 1), 8.0),
                            active=jnp.ones((2, 1), bool))  # 15 / 20 m behind the ego's rear
    ego_rows, agent_rows = jax.jit(jax.vmap(_closed_loop, in_axes=(0, 0, None)))(ego0, agents0, paths)
    assert np.all(np.asarray(ego_rows[:, -1, 3]) < 0.3)  # the ego came (nearly) to a stop
    assert np.all(np.asarray(agent_rows[:, 0, -1, 3]) < 3.0)  # the agent behind slowed from 8 m/s
    base = rb.make_rollout(rb.straight_ego(), [np.zeros((rb.T, 7), np.float32)], [VEHICLE])
    rollouts = [Rollout(**{**vars(base), "ego": np.asarray(ego_rows[i]),
                           "objects": np.concatenate([np.asarray(agent_rows[i]), base.objects[1:]]),
                           "objects_valid": base.objects_valid}).validate() for i in range(2)]
    results, score = jax.jit(jax.vmap(lambda r: scores.score_rollout(r, cfg=CFG)))(rb.stack(rollouts))
    for name in ("no_ego_at_fault_collisions", "drivable_area_compliance",
                 "driving_direction_compliance", "time_to_collision_within_bound"):
        np.testing.assert_array_equal(results[name].value, [1.0, 1.0], err_msg=name)
    gaps = (ego_rows[:, :, 0] + 1.461 - 5.176 / 2) - (agent_rows[:, 0, :, 0] + 4.5 / 2)
    assert float(jnp.min(gaps)) > 0.9  # the IDM kept at least ~s0 behind the ego's rear
    assert np.all((np.asarray(score) > 0.3) & (np.asarray(score) <= 1.0))

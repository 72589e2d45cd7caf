"""Closed-loop simulation of one scene: one `lax.scan` over 0.1 s steps, then nuPlan's metrics.

    run = jax.jit(jax.vmap(functools.partial(simulate, planner_fn, num_steps=150,
                                             reactive=False, scene_cfg=..., planner_cfg=...,
                                             sim_cfg=...), in_axes=(None, 0, 0)))
    out = run(params, stacked_worlds, keys)            # CL-NR
    # CL-R: pass agents=stack_reactive_agents([...]) (keyword arguments are vmapped on axis 0)

Every step k (0 = t0; world step H + k):
1. the planner's Scene from the simulated ego history (features.scene_at); objects from the
   log (non-reactive) or from the simulated object window (reactive); the reference paths
   re-cut near the last step's cut (features.path_cut_index), so they never jump;
2. the expert: the logged ego future (80, 3) in the simulated ego's frame at k, masked past
   the log (masked poses are filled by constant-velocity extrapolation from the last logged
   pose, so a log-replay plan stays drivable at the log's end);
3. the planner (which also sees the last step's plan, for the tree planners' switching
   term) -> plan (80, 3) in the ego frame -> world frame;
4. the LQR tracker + bicycle follow the plan (`plan_reference`: the plan's own t = 0 pose,
   extrapolated back from its first two poses, heads the reference, so a plan that does not
   start at the ego, e.g. log replay, pulls the ego back onto itself);
5. reactive: IDM agents (the vehicles present at t0, on lane paths from sim.agent_paths)
   advance with the ego box, the other agents and the LOG_OBSTACLES nearest log-replayed
   objects as possible leaders and red-light path samples as stop lines; an agent farther than
   IDMConfig.removal_distance from the ego is removed for good (invalid from then on);
6. the ego metric row and every object's box are recorded.
After the scan (T = num_steps + 1 rows, steps 0 .. num_steps) the metrics' Rollout is built:
expert = the logged rear axle (filled as above), speed limit of the lane under the ego's box
centre where known (an intersection lane: the largest limit of its neighbours),
route = world.route, and a MetricMap of the METRIC_LANES lanes nearest the simulated ego path
with the world's per-point half widths where the source has them (world.lane_half_width_known)
and `lane_half_width` (1.75 m) elsewhere, and the world's drivable polygons (road corridors
near the logged path, sim.drivable_map) passed through: the drivable area is the union of the
lane strips and those polygons. A lane counts as an intersection lane when it has a traffic
light observed in the window, has two or more predecessors, or branches off a fork.
Units: metres, seconds, m/s, radians; world frame of the SimScenario.
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dtpp_jax.config import PlannerConfig, SceneConfig
from dtpp_jax.data import scene_features
from dtpp_jax.geometry import (FAR_DISTANCE_M, FAR_SQUARED_DISTANCE_M2, poses_from_frame,
                               poses_to_frame, wrap_angle)
from dtpp_jax.planner.interface import PlannerInput
from dtpp_jax.sim import bicycle, drivable_map, features, geometry, idm, scores, tracker
from dtpp_jax.sim.agent_paths import ReactiveAgents
from dtpp_jax.sim.metrics import STATIC, MetricMap, Rollout
from dtpp_jax.config_sim import SimConfig
from dtpp_jax.sim.world import SimScenario

METRIC_LANES = 64  # lanes handed to the metrics (nearest to the simulated ego path)
LANE_HALF_WIDTH_M = drivable_map.DEFAULT_HALF_WIDTH_M
LOG_OBSTACLES = 16  # log-replayed objects an IDM agent may follow (nearest to the ego)
PLAN_EVERY = 10  # store the whole plan every this many steps
ACCEL_WINDOW_STEPS = 5  # initial acceleration: mean over the last 0.5 s of the log
_RED = 2  # column of red in the traffic-light one-hot [green, yellow, red, unknown]
_UNKNOWN = 3


@struct.dataclass
class ClosedLoopOutput:
    """One simulated scene. T = num_steps + 1 rows (steps 0 .. num_steps), N objects.

    Fields:
      ego: (T, 6) metric rows [x, y, yaw, v, accel, yaw_rate] of the simulated rear axle.
      expert: (T, 3) logged rear axle x, y, yaw (filled past the log).
      objects: (N, T, 7) [x, y, yaw, vx, vy, length, width] box centres (log or IDM).
      objects_valid: (N, T) bool.
      plan_first_pose: (num_steps, 3) world pose of each plan at t = 0.1 s.
      plans: (ceil(num_steps / PLAN_EVERY), 80, 3) world-frame plans of steps 0, 10, 20, ...
      plan_valid: (num_steps,) bool, the planner's own plan was used (no fallback).
      path_cut: (num_steps, P) int32 world-path sample where each step re-cut the paths.
      metrics: {name: MetricResult(value (), valid ())}, sim.metrics.METRICS.
      score: () closed-loop score in [0, 1].
      fallback_steps: () int32, steps whose plan was a fallback (~plan_valid).
      idm_agents_active: () int32, IDM agents still simulated at the end (0 non-reactive).
    """

    ego: Any
    expert: Any
    objects: Any
    objects_valid: Any
    plan_first_pose: Any
    plans: Any
    plan_valid: Any
    path_cut: Any
    metrics: Any
    score: Any
    fallback_steps: Any
    idm_agents_active: Any


@struct.dataclass
class _Carry:
    ego: bicycle.EgoState
    history: Any  # (H, 7) world frame, features.ego_history_row layout
    window: features.ObjectWindow | None  # reactive: the last H + 1 object steps
    agents: idm.IDMAgents | None
    plans: Any  # (ceil(num_steps / PLAN_EVERY), 80, 3)
    path_cut: Any  # (P,) int32 world-path sample of each path's last re-cut
    previous_plan: Any  # (80, 3) world frame, the last step's plan
    previous_valid: Any  # () bool, False before the first plan


def simulate(planner_fn: Callable, params, world: SimScenario, key,
             agents: ReactiveAgents | None = None, *, num_steps: int, reactive: bool,
             scene_cfg: SceneConfig = SceneConfig(), planner_cfg: PlannerConfig = PlannerConfig(),
             sim_cfg: SimConfig = SimConfig(), lane_half_width: float = LANE_HALF_WIDTH_M
             ) -> ClosedLoopOutput:
    """Simulate one (unbatched) scene for `num_steps` steps of 0.1 s (module docstring).

    Args:
      planner_fn: planner.interface PlannerFn (params, PlannerInput, key) -> PlannerResult.
      params: the planner's parameters (any pytree; None for baselines).
      world: SimScenario with at least num_steps logged steps after t0 (T_world >= H + 1 +
        num_steps); world.t0_index must equal scene_cfg.history_steps (as the builder makes).
      key: PRNG key; step k uses fold_in(key, k).
      agents: ReactiveAgents of this world (required when reactive).
      lane_half_width: m, the metrics' half width of lane points without a source width.
    Returns: ClosedLoopOutput. Raises ValueError (static checks) for too few world steps or
      reactive without agents.
    """
    t0 = scene_cfg.history_steps
    if num_steps < 1 or world.ego_log.shape[-2] < t0 + 1 + num_steps:
        raise ValueError(f"simulate: num_steps={num_steps} needs a SimScenario of >= "
                         f"{t0 + 1 + num_steps} steps (world.ego_log has shape "
                         f"{world.ego_log.shape}); build it with num_steps >= {num_steps}")
    if reactive and agents is None:
        raise ValueError("simulate: reactive=True needs agents (sim.agent_paths.reactive_agents)")
    world = jax.tree_util.tree_map(jnp.asarray, world)  # numpy worlds index with traced rows
    dt = scene_cfg.dt
    expert_poses, expert_valid = filled_ego_log(world, scene_cfg.future_steps, dt=dt)
    ego0 = _initial_ego(world, t0, dt, sim_cfg)
    if reactive:
        agents0 = idm.agents_from_boxes(world.objects[jnp.maximum(agents.rows, 0), t0],
                                        agents.present, agents.paths)
        window = features.log_objects(world, 0, scene_cfg=scene_cfg)
        now, valid = _objects_now(world, agents, agents0, t0)
        window = features.ObjectWindow(states=window.states.at[:, -1].set(now),
                                       valid=window.valid.at[:, -1].set(valid))
    else:
        agents0, window = None, None
    plan_slots = -(-num_steps // PLAN_EVERY)
    carry0 = _Carry(ego=ego0, history=features.log_ego_history(world, 0, scene_cfg=scene_cfg),
                    window=window, agents=agents0,
                    plans=jnp.zeros((plan_slots, scene_cfg.future_steps, 3), jnp.float32),
                    path_cut=features.path_cut_index(world, ego0.pose()),
                    previous_plan=jnp.zeros((scene_cfg.future_steps, 3), jnp.float32),
                    previous_valid=jnp.bool_(False))

    def step(carry: _Carry, k):
        objects, objects_valid = _current_objects(world, carry, t0 + k)
        pose = carry.ego.pose()
        path_cut = features.path_cut_index(world, pose, carry.path_cut)
        scene = features.scene_at(world, k, carry.history, carry.window, scene_cfg=scene_cfg,
                                  planner_cfg=planner_cfg, path_cut=path_cut)
        future = jax.lax.dynamic_slice_in_dim(expert_poses, t0 + k + 1, scene_cfg.future_steps)
        future_valid = jax.lax.dynamic_slice_in_dim(expert_valid, t0 + k + 1,
                                                    scene_cfg.future_steps)
        inputs = PlannerInput(scene=scene, expert=poses_to_frame(future, pose),
                              expert_valid=future_valid,
                              previous_plan=poses_to_frame(carry.previous_plan, pose),
                              previous_valid=carry.previous_valid)
        result = planner_fn(params, inputs, jax.random.fold_in(key, k))
        plan = poses_from_frame(result.plan.astype(jnp.float32), pose)
        ego = tracker.track_step(carry.ego, plan_reference(plan), dt, cfg=sim_cfg)
        history = jnp.concatenate([carry.history[1:], features.ego_history_row(
            ego.x, ego.y, ego.yaw, ego.v, ego.accel, ego.yaw_rate)[None]], axis=0)
        slot = k // PLAN_EVERY
        plans = carry.plans.at[slot].set(jnp.where(k % PLAN_EVERY == 0, plan, carry.plans[slot]))
        new_agents, new_window = carry.agents, carry.window
        if reactive:
            new_agents = _advance_agents(world, agents, carry, objects, objects_valid, t0 + k,
                                         dt, sim_cfg)
            now, valid = _objects_now(world, agents, new_agents, t0 + k + 1)
            new_window = features.ObjectWindow(
                states=jnp.concatenate([carry.window.states[:, 1:], now[:, None]], axis=1),
                valid=jnp.concatenate([carry.window.valid[:, 1:], valid[:, None]], axis=1))
        record = (bicycle.metric_row(carry.ego), objects, objects_valid, plan[0], result.valid,
                  path_cut)
        return _Carry(ego=ego, history=history, window=new_window, agents=new_agents,
                      plans=plans, path_cut=path_cut, previous_plan=plan,
                      previous_valid=jnp.bool_(True)), record

    last, (ego_rows, objects, objects_valid, first_pose, plan_valid, path_cuts) = jax.lax.scan(
        step, carry0, jnp.arange(num_steps))
    final_objects, final_valid = _current_objects(world, last, t0 + num_steps)
    ego_rows = jnp.concatenate([ego_rows, bicycle.metric_row(last.ego)[None]], axis=0)
    objects = jnp.concatenate([objects, final_objects[None]], axis=0).swapaxes(0, 1)
    objects_valid = jnp.concatenate([objects_valid, final_valid[None]], axis=0).swapaxes(0, 1)
    expert = expert_poses[t0: t0 + num_steps + 1]
    rollout = build_rollout(world, ego_rows, objects, objects_valid, expert, sim_cfg=sim_cfg,
                            lane_half_width=lane_half_width)
    results, score = scores.score_rollout(rollout, cfg=sim_cfg)
    active = jnp.sum(last.agents.active).astype(jnp.int32) if reactive else jnp.int32(0)
    return ClosedLoopOutput(
        ego=ego_rows, expert=expert, objects=objects, objects_valid=objects_valid,
        plan_first_pose=first_pose, plans=last.plans, plan_valid=plan_valid,
        path_cut=path_cuts, metrics=results,
        score=score, fallback_steps=jnp.sum(~plan_valid).astype(jnp.int32),
        idm_agents_active=active)


def replay_inputs(world: SimScenario, out: ClosedLoopOutput, step: int, *,
                  scene_cfg: SceneConfig = SceneConfig(),
                  planner_cfg: PlannerConfig = PlannerConfig()) -> PlannerInput:
    """The PlannerInput a non-reactive simulation handed its planner at `step` (0 ..
    num_steps - 1), rebuilt from its output: what the planner saw when it chose.

    The ego history is the log's before t0 and the simulated rows after; the paths are cut
    where the simulation cut them. previous_plan is the stored plan of the step before when
    that step's plan is stored (PLAN_EVERY), else marked invalid.
    """
    world = jax.tree_util.tree_map(jnp.asarray, world)
    rows = jnp.asarray(out.ego)
    simulated = features.ego_history_row(*[rows[1: step + 1, c] for c in range(6)])
    history = jnp.concatenate([features.log_ego_history(world, 0, scene_cfg=scene_cfg),
                               simulated], axis=0)[-scene_cfg.history_steps:]
    scene = features.scene_at(world, step, history, scene_cfg=scene_cfg,
                              planner_cfg=planner_cfg, path_cut=jnp.asarray(out.path_cut)[step])
    pose = rows[step, :3]
    expert_poses, expert_valid = filled_ego_log(world, scene_cfg.future_steps, dt=scene_cfg.dt)
    start = int(world.t0_index) + step + 1
    stored = step >= 1 and (step - 1) % PLAN_EVERY == 0
    previous = jnp.asarray(out.plans)[(step - 1) // PLAN_EVERY] if stored else \
        jnp.zeros((scene_cfg.future_steps, 3), jnp.float32)
    return PlannerInput(
        scene=scene, expert=poses_to_frame(expert_poses[start: start + scene_cfg.future_steps], pose),
        expert_valid=expert_valid[start: start + scene_cfg.future_steps],
        previous_plan=poses_to_frame(previous, pose), previous_valid=jnp.bool_(stored))


def departure_step(out: ClosedLoopOutput, world: SimScenario, *, threshold_m: float = 2.0
                   ) -> int:
    """The first step (host int) whose simulated rear axle lies more than `threshold_m` from
    the expert route (world.route), else the step farthest from it."""
    route = np.asarray(world.route)[np.asarray(world.route_valid)]
    ego = np.asarray(out.ego)[:-1, :2]
    gap = np.sqrt(((ego[:, None] - route[None]) ** 2).sum(-1)).min(axis=1)
    off = np.flatnonzero(gap > threshold_m)
    return int(off[0]) if len(off) else int(np.argmax(gap))


# ------------------------------------------------------------------------------- frames


def plan_reference(plan):
    """Tracker reference (T + 1, 3) from a world plan (T, 3) at t = dt .. T dt: the plan's
    t = 0 pose (linear extrapolation back from its first two poses) followed by the plan."""
    start_xy = 2.0 * plan[0, :2] - plan[1, :2]
    start_yaw = plan[0, 2] - wrap_angle(plan[1, 2] - plan[0, 2])
    start = jnp.concatenate([start_xy, wrap_angle(start_yaw)[None]])
    return jnp.concatenate([start[None], plan], axis=0)


def filled_ego_log(world: SimScenario, extra: int, *, dt: float = 0.1):
    """Logged rear-axle poses (T_world + extra, 3) and their validity (T_world + extra,):
    an unobserved step (or one past the log) holds the last observed pose moved on at its
    logged speed along its heading (constant velocity), so every row is finite and drivable."""
    steps = world.ego_log.shape[0]
    valid = jnp.concatenate([world.ego_valid, jnp.zeros((extra,), bool)])
    index = jnp.arange(steps + extra)
    last = jax.lax.cummax(jnp.where(valid, index, -1), axis=0)
    last = jnp.where(last < 0, jnp.argmax(world.ego_valid), last)
    base = world.ego_log[last]
    travelled = base[:, 3] * (index - last).astype(jnp.float32) * dt
    poses = jnp.stack([base[:, 0] + travelled * jnp.cos(base[:, 2]),
                       base[:, 1] + travelled * jnp.sin(base[:, 2]), base[:, 2]], axis=-1)
    return poses, valid


def _initial_ego(world: SimScenario, t0: int, dt: float, sim_cfg: SimConfig) -> bicycle.EgoState:
    """The logged ego at t0: pose, body speed, the mean acceleration of the last
    ACCEL_WINDOW_STEPS logged steps (logged accelerations are too noisy: nuScenes has spikes
    of 10+ m/s^2) and the steering angle of the logged heading change over the last step
    (0 below 1 m/s or without a previous step)."""
    now, before = world.ego_log[t0], world.ego_log[t0 - 1]
    earlier_valid = world.ego_valid[t0 - ACCEL_WINDOW_STEPS]
    accel = jnp.where(earlier_valid, (now[3] - world.ego_log[t0 - ACCEL_WINDOW_STEPS, 3])
                      / (ACCEL_WINDOW_STEPS * dt), 0.0)
    yaw_rate = jnp.where(world.ego_valid[t0 - 1], wrap_angle(now[2] - before[2]) / dt, 0.0)
    moving = now[3] > 1.0
    curvature = jnp.where(moving, yaw_rate / jnp.where(moving, now[3], 1.0), 0.0)
    vehicle = sim_cfg.vehicle
    steer = jnp.clip(jnp.arctan(vehicle.wheelbase * curvature), -vehicle.max_steer,
                     vehicle.max_steer)
    return bicycle.initial_state(now[0], now[1], now[2], now[3], accel, steer, cfg=vehicle)


# ------------------------------------------------------------------------------ objects


def _current_objects(world: SimScenario, carry: _Carry, world_step):
    """(N, 7) object boxes and (N,) validity at a world step: the log, or (reactive) the
    newest column of the simulated window."""
    if carry.window is not None:
        return carry.window.states[:, -1], carry.window.valid[:, -1]
    states = jax.lax.dynamic_index_in_dim(world.objects, world_step, axis=1, keepdims=False)
    valid = jax.lax.dynamic_index_in_dim(world.objects_valid, world_step, axis=1,
                                         keepdims=False)
    return states, valid


def _agent_slots(agents: ReactiveAgents, num_objects: int):
    """(N,) bool object row is an IDM agent, (N,) int32 its agent slot (0 otherwise)."""
    rows = jnp.where(agents.present, agents.rows, num_objects)  # padding: out of range, dropped
    slots = jnp.arange(rows.shape[0], dtype=jnp.int32)
    is_agent = jnp.zeros((num_objects,), bool).at[rows].set(True, mode="drop")
    slot = jnp.zeros((num_objects,), jnp.int32).at[rows].set(slots, mode="drop")
    return is_agent, slot


def _objects_now(world: SimScenario, agents: ReactiveAgents, state: idm.IDMAgents, world_step):
    """(N, 7) boxes and (N,) validity at a world step: IDM agents from their state (valid
    while active), every other object from the log."""
    num_objects = world.objects.shape[0]
    is_agent, slot = _agent_slots(agents, num_objects)
    log = jax.lax.dynamic_index_in_dim(world.objects, world_step, axis=1, keepdims=False)
    log_valid = jax.lax.dynamic_index_in_dim(world.objects_valid, world_step, axis=1,
                                             keepdims=False)
    boxes = idm.agent_boxes(state, agents.paths)[slot]
    return (jnp.where(is_agent[:, None], boxes, log),
            jnp.where(is_agent, state.active[slot], log_valid))


def _advance_agents(world: SimScenario, agents: ReactiveAgents, carry: _Carry, objects,
                    objects_valid, world_step, dt: float, sim_cfg: SimConfig) -> idm.IDMAgents:
    """One IDM step of every agent: leaders are the ego, the other agents, the nearest
    log-replayed objects; red-light samples of the agents' paths are stop regions."""
    ego = carry.ego
    box = bicycle.center_box(ego, cfg=sim_cfg.vehicle)  # [x, y, yaw, length, width]
    ego_box = jnp.concatenate([box[:3], ego.v * geometry.heading_vector(ego.yaw),
                               world.ego_size.astype(box.dtype)])  # the test vehicle's box
    is_agent, _ = _agent_slots(agents, world.objects.shape[0])
    replayed = objects_valid & ~is_agent
    count = min(LOG_OBSTACLES, objects.shape[0])
    distance = jnp.hypot(objects[:, 0] - box[0], objects[:, 1] - box[1])
    _, nearest = jax.lax.top_k(jnp.where(replayed, -distance, -jnp.inf), count)
    lights = jax.lax.dynamic_index_in_dim(world.lane_lights, world_step, axis=1,
                                          keepdims=False)  # (L, 4)
    red = lights[jnp.maximum(agents.sample_lane, 0), _RED] & (agents.sample_lane >= 0)
    return idm.idm_step(carry.agents, agents.paths, ego_box, stop_region=red,
                        obstacles=objects[nearest], obstacles_valid=replayed[nearest], dt=dt,
                        cfg=sim_cfg.idm)


# ------------------------------------------------------------------------------ metrics


def build_rollout(world: SimScenario, ego_rows, objects, objects_valid, expert, *,
                  sim_cfg: SimConfig = SimConfig(), lane_half_width: float = LANE_HALF_WIDTH_M,
                  num_lanes: int = METRIC_LANES) -> Rollout:
    """The metrics' Rollout of a simulated scene (module docstring for the map rules).

    ego_rows (T, 6) metric rows; objects (N, T, 7), objects_valid (N, T); expert (T, 3).
    """
    world = jax.tree_util.tree_map(jnp.asarray, world)
    lane_map, rows = metric_map(world, ego_rows[:, :2], num_lanes=num_lanes,
                                half_width=lane_half_width)
    limit, limit_valid = ego_speed_limits(world, rows, ego_rows, sim_cfg=sim_cfg)
    types = jnp.where(world.objects_static, STATIC,
                      jnp.argmax(world.object_types, axis=-1)).astype(jnp.int32)
    return Rollout(ego=ego_rows, objects=objects, object_types=types,
                   objects_valid=objects_valid, expert=expert, speed_limit=limit,
                   speed_limit_valid=limit_valid, route=world.route, route_valid=world.route_valid,
                   map=lane_map, ego_size=world.ego_size)


def metric_map(world: SimScenario, ego_xy, *, num_lanes: int = METRIC_LANES,
               half_width: float = LANE_HALF_WIDTH_M):
    """MetricMap of the `num_lanes` world lanes nearest the ego path (T, 2) and their world
    rows (num_lanes,); unpicked slots are all-invalid lanes. Half widths (m): the world's
    where known, `half_width` elsewhere; the world's drivable polygons (G, V, 2) as they are."""
    lanes_xy, lanes_valid = world.lanes[..., :2], world.lanes_valid
    sampled = ego_xy[::5]  # every 0.5 s is enough to find the lanes the ego passes
    gaps = jnp.min(jnp.where(lanes_valid[None], jnp.sum(
        (lanes_xy[None] - sampled[:, None, None]) ** 2, axis=-1), FAR_SQUARED_DISTANCE_M2), axis=(0, 2))
    count = min(num_lanes, lanes_xy.shape[0])
    usable = jnp.sum(lanes_valid, axis=-1) >= 2
    _, rows = jax.lax.top_k(jnp.where(usable, -gaps, -jnp.inf), count)
    picked = usable[rows]
    valid = lanes_valid[rows] & picked[:, None]
    widths = jnp.where(world.lane_half_width_known, world.lane_half_widths,
                       jnp.float32(half_width))[rows]
    lane_map = MetricMap(
        lane_centerlines=jnp.where(valid[..., None], lanes_xy[rows], 0.0),
        lane_half_widths=widths.astype(jnp.float32), lane_valid=valid,
        lane_in_intersection=intersection_lanes(world)[rows] & picked,
        drivable_polygons=world.drivable_polygons,
        drivable_polygons_valid=world.drivable_polygons_valid)
    return lane_map, jnp.where(picked, rows, -1)


def intersection_lanes(world: SimScenario):
    """(L,) bool: lanes with an observed traffic light, >= 2 predecessors, or a fork parent."""
    lit = jnp.any(world.lane_lights[..., :_UNKNOWN], axis=(1, 2))
    successors = world.lane_successors  # (L, M) rows, -1 padding
    num_lanes = successors.shape[0]
    real = successors >= 0
    target = jnp.where(real, successors, num_lanes)  # padding dropped below
    predecessors = jnp.zeros((num_lanes,), jnp.int32).at[target.ravel()].add(1, mode="drop")
    forks = jnp.sum(real, axis=-1) >= 2  # (L,)
    fork_child = jnp.zeros((num_lanes,), bool).at[
        jnp.where(real & forks[:, None], successors, num_lanes).ravel()].set(True, mode="drop")
    return lit | (predecessors >= 2) | fork_child


def ego_speed_limits(world: SimScenario, rows, ego_rows, *, sim_cfg: SimConfig = SimConfig()):
    """(T,) m/s speed limit of the lane under the ego's box centre at each step and (T,)
    whether it is known: the nearest point of the lanes `rows` (K,) (-1 unused) within
    ROUTE_MATCH_DISTANCE_M heading within ROUTE_MATCH_HEADING_RAD. An intersection lane
    (intersection_lanes, nuPlan's lane connector) has the largest limit of its predecessor
    and successor lanes (connector_speed_limits)."""
    offset = sim_cfg.vehicle.rear_axle_to_center
    centre = ego_rows[:, :2] + offset * geometry.heading_vector(ego_rows[:, 2])  # (T, 2)
    lanes = world.lanes[jnp.maximum(rows, 0)]  # (K, Q, 3)
    valid = world.lanes_valid[jnp.maximum(rows, 0)] & (rows >= 0)[:, None]
    distance = jnp.hypot(lanes[None, ..., 0] - centre[:, None, None, 0],
                         lanes[None, ..., 1] - centre[:, None, None, 1])  # (T, K, Q)
    turn = jnp.abs(wrap_angle(lanes[None, ..., 2] - ego_rows[:, None, None, 2]))
    match = valid[None] & (distance <= scene_features.ROUTE_MATCH_DISTANCE_M) & (
        turn <= scene_features.ROUTE_MATCH_HEADING_RAD)
    nearest = jnp.min(jnp.where(match, distance, FAR_DISTANCE_M), axis=-1)  # (T, K)
    lane = jnp.maximum(rows, 0)[jnp.argmin(nearest, axis=-1)]  # (T,)
    limits, limits_known = connector_speed_limits(
        world.lane_speed_limit, world.lane_speed_limit_valid, world.lane_successors,
        intersection_lanes(world))
    known = jnp.any(match, axis=(1, 2)) & limits_known[lane]
    return jnp.where(known, limits[lane], 0.0), known


def connector_speed_limits(limits, limits_known, successors, connector):
    """Per-lane speed limits as nuPlan reads them: (L,) m/s and (L,) bool known.

    limits (L,) m/s, limits_known (L,) bool, successors (L, M) int32 lane rows (-1 padding),
    connector (L,) bool. A lane has its own limit; a connector the largest limit of its
    predecessor and successor lanes, known only when it has some and all of theirs are known.
    """
    num_lanes = limits.shape[0]
    target = jnp.where(successors >= 0, successors, num_lanes)  # padding dropped below
    follows = jnp.zeros((num_lanes, num_lanes), bool).at[
        jnp.arange(num_lanes)[:, None], target].set(True, mode="drop")  # [i, j]: j follows i
    neighbours = follows | follows.T
    largest = jnp.max(jnp.where(neighbours, limits[None, :], -jnp.inf), axis=-1)
    all_known = jnp.any(neighbours, axis=-1) & jnp.all(~neighbours | limits_known[None, :], axis=-1)
    return (jnp.where(connector, jnp.where(all_known, largest, 0.0), limits),
            jnp.where(connector, all_known, limits_known))

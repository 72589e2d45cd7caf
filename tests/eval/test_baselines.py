"""IDM and PDM-Closed-style baselines on hand-made roads (dtpp_jax.eval.baselines).

Scenes come from dtpp_jax.data.synthetic (a straight road along +x from x = -20 to 80 m with
lanes at y = -3.5, 0, 3.5 (or one lane at y = 0), route lane y = 0, reference path 0 along
y = 0) with hand-placed agents.
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import configs
from dtpp_jax.config import replace
from dtpp_jax.config_eval import BaselineConfig
from dtpp_jax.data.synthetic import synthetic_batch, synthetic_sample
from dtpp_jax.eval import baselines
from dtpp_jax.sim import bicycle, tracker
from dtpp_jax.sim.bicycle import rear_axle_to_center_box
from dtpp_jax.sim.geometry import box_corners, boxes_overlap
from dtpp_jax.sim.metrics import MetricMap, Rollout, evaluate_metrics

CFG = configs.load("tiny")
BASE = BaselineConfig()
VEHICLE = BASE.sim.vehicle
FRONT = VEHICLE.rear_axle_to_center + 0.5 * VEHICLE.length  # rear axle -> bumper
AGENT_LENGTH, AGENT_WIDTH = 4.5, 1.9
HISTORY = np.arange(-(CFG.scene.history_steps - 1), 1) * CFG.scene.dt
LANE_START, LANE_END = -20.0, 80.0  # synthetic lanes run along x over this range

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


def _straight_path(y):
    """(S, 4) path along y = `y` from x = 0, every path_spacing m."""
    s = np.arange(CFG.scene.path_samples) * CFG.planner.path_spacing
    return np.stack([s, np.full_like(s, y), 0 * s, 0 * s], axis=-1).astype(np.float32)


def _speeds(plan):
    """Speeds (80,) m/s from consecutive plan positions (the first from the origin)."""
    xy = np.concatenate([np.zeros((1, 2)), np.asarray(plan)[:, :2]])
    return np.linalg.norm(np.diff(xy, axis=0), axis=-1) / CFG.scene.dt


def _offset_of(index):
    return BASE.lateral_offsets[index // len(BASE.speed_fractions)]


def _chosen(result):
    best = int(result.best)
    np.testing.assert_array_equal(result.plan, result.proposals[best])
    return best


# ------------------------------------------------------------------ paths and the route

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


def test_baselines_follow_the_path_along_the_route_lanes_when_the_first_path_leaves_it():
    # Path 0 keeps the ego's lane (y = 0), path 1 runs along the left lane (y = 3.5).
    scene = _road_scene(speed=8.0)
    paths = np.zeros_like(np.asarray(scene.paths))
    valid = np.zeros_like(np.asarray(scene.paths_valid))
    paths[0], paths[1] = _straight_path(0.0), _straight_path(3.5)
    valid[0, :800], valid[1, :800] = True, True
    route, route_valid = np.array(scene.route_lanes), np.array(scene.route_lanes_valid)
    scene = scene.replace(paths=paths, paths_valid=valid)
    coverage = jax.jit(functools.partial(
        baselines.route_coverage, spacing=0.1, match_distance=1.0, match_heading=0.5,
        check_length=60.0, stride=10))
    line = jax.jit(lambda s: baselines.centreline(s, cfg=CFG))
    # Route lane at y = 0: path 0 is the route centreline.
    np.testing.assert_allclose(coverage(scene), [1.0, 0.0, 0.0])
    assert int(line(scene).index) == 0
    # Route lane moved to y = 3.5 (the expert changes lanes): path 1 is followed ...
    left = scene.replace(route_lanes=route + np.array([0.0, 3.5, 0.0], np.float32))
    np.testing.assert_allclose(coverage(left), [0.0, 1.0, 0.0])
    assert int(line(left).index) == 1
    plan, usable = _IDM(left)
    assert bool(usable) and abs(float(plan[-1, 1]) - 3.5) < 0.05
    assert int(_PDM(left).centreline) == 1
    # ... half of it on the route (route lane only up to x = 30 m) still beats none by more
    # than the margin (0.25).
    half = route_valid.copy()
    half[0] = route[0, :, 0] <= 30.0
    partial = left.replace(route_lanes_valid=half)
    assert 0.4 < float(coverage(partial)[1]) < 0.6 and int(line(partial).index) == 1
    # Both on route lanes, the first path a little less (0.75 against 1.0): it is kept.
    both, both_valid = route.copy(), route_valid.copy()
    both[1], both_valid[1] = route[0] + np.array([0.0, 3.5, 0.0], np.float32), True
    both_valid[0] = route[0, :, 0] <= 45.0
    near_tie = scene.replace(route_lanes=both, route_lanes_valid=both_valid)
    np.testing.assert_allclose(coverage(near_tie)[:2], [46 / 61, 1.0], atol=0.02)
    assert int(line(near_tie).index) == 0
    # Without route lanes: the planner's first path.
    none = scene.replace(route_lanes_valid=np.zeros_like(route_valid))
    np.testing.assert_array_equal(coverage(none), 0.0)
    assert int(line(none).index) == 0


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


def _with_lit_lane(scene, points, column):
    """The scene plus a lane of `points` (Q, 3) x, y, heading whose light is `column` of
    scene.LANE_COLUMNS (3 green, 5 red): an intersection connector."""
    lanes, valid = np.array(scene.lanes), np.array(scene.lanes_valid)
    free = int(np.flatnonzero(~valid[:, 0])[0])
    lanes[free] = 0.0
    lanes[free, :, :3] = points
    lanes[free, :, column] = 1.0
    valid[free] = True
    return scene.replace(lanes=lanes, lanes_valid=valid)


def _with_light(scene, start, end, column):
    """A lit connector along y = 0 from x = start to end, ahead of the ego."""
    x = np.linspace(start, end, scene.lanes.shape[1])
    return _with_lit_lane(scene, np.stack([x, 0 * x, 0 * x], axis=-1), column)


def test_idm_stops_at_a_red_light_ahead_and_not_for_green_or_one_it_is_in():
    scene = _road_scene(speed=10.0)
    free, _ = _IDM(scene)
    red, _ = _IDM(_with_light(scene, 30.0, 60.0, 5))
    bumper = np.asarray(red[:, 0]) + FRONT
    # Stops with its bumper before the line (found to within 1 m), at IDM's minimum gap.
    assert bumper.max() < 30.0 and bumper[-1] > 30.0 - BASE.idm.min_gap - 1.5
    assert _speeds(red)[-10:].max() < 0.5
    green, _ = _IDM(_with_light(scene, 30.0, 60.0, 3))
    np.testing.assert_allclose(green, free, atol=1e-5)
    inside, _ = _IDM(_with_light(scene, -10.0, 40.0, 5))  # already past its stop line
    np.testing.assert_allclose(inside, free, atol=1e-5)
    # PDM's proposals all stop for it.
    assert float(np.max(np.asarray(_PDM(_with_light(scene, 30.0, 60.0, 5)).proposals[..., 0]))
                 ) + FRONT < 30.0


def _with_turning_light(scene, start, column):
    """The scene plus a connector lit `column` that starts at x = start on y = 0, runs 4 m
    along the road and turns off to the left at 60 degrees (a left turn beside a straight)."""
    s = np.linspace(0.0, 30.0, scene.lanes.shape[1])
    turn, bent = np.radians(60.0), np.maximum(s - 4.0, 0.0)
    points = np.stack([start + np.minimum(s, 4.0) + bent * np.cos(turn), bent * np.sin(turn),
                       np.where(s > 4.0, turn, 0.0)], axis=-1)
    return _with_lit_lane(scene, points, column)


def test_a_red_connector_beside_the_green_one_the_path_follows_does_not_stop_it():
    scene = _road_scene(speed=10.0)
    free, _ = _IDM(scene)
    straight_green = _with_light(scene, 30.0, 60.0, 3)
    beside, _ = _IDM(_with_turning_light(straight_green, 30.0, 5))  # the left turn is red
    np.testing.assert_allclose(beside, free, atol=1e-5)
    # The straight connector red, the left turn beside it green: it stops at the line.
    stopped, _ = _IDM(_with_turning_light(_with_light(scene, 30.0, 60.0, 5), 30.0, 3))
    assert float(np.asarray(stopped[:, 0]).max()) + FRONT < 30.0


def test_agent_types_map_the_one_hot_columns_to_the_metric_types():
    one_hot = jnp.asarray([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]], jnp.float32)
    np.testing.assert_array_equal(baselines.agent_types(one_hot), [0, 1, 2, 3])


# ------------------------------------------------------------------ PDM: simulation

def test_proposals_are_tracked_as_the_simulator_tracks_a_plan():
    scene = _road_scene([(30.0, 0.0, 0.0, 0.0)], speed=10.0)
    result = _PDM(scene)
    state = bicycle.initial_state(0.0, 0.0, 0.0, 10.0, 0.0, 0.0, cfg=VEHICLE)
    window = BASE.sim.tracker.horizon_steps + 2
    for index in (0, 7, 14):  # slowest on the centreline, middle offset, fastest offset
        reference = np.concatenate([np.zeros((1, 3)), np.asarray(result.proposals[index])])
        current, rows = state, [bicycle.metric_row(state)]
        for k in range(BASE.score_steps):  # the simulator's loop, written out
            current = tracker.track_step(current, jnp.asarray(reference[k:k + window]),
                                         CFG.scene.dt, cfg=BASE.sim)
            rows.append(bicycle.metric_row(current))
        np.testing.assert_allclose(result.simulated[index], np.stack(rows), atol=2e-4)
    # The tracker lags the plan along the road (up to ~3 m after 4 s of braking from 10 to
    # 3 m/s) but holds its lateral offset: y = 0 on the centreline, +-1 m at the end else.
    lag = result.proposals[:, BASE.score_steps - 1, 0] - result.simulated[:, -1, 0]
    assert np.all(np.abs(lag) < 3.5)
    lanes = len(BASE.speed_fractions)
    np.testing.assert_allclose(result.simulated[:lanes, :, 1], 0.0, atol=1e-4)
    offsets = np.repeat(BASE.lateral_offsets, lanes)
    fast = BASE.speed_fractions.index(1.0) + lanes * np.arange(len(BASE.lateral_offsets))
    np.testing.assert_allclose(result.simulated[fast, -1, 1], offsets[fast], atol=0.3)


def test_the_ego_state_starts_from_the_scene_history():
    scene = _road_scene(speed=6.0)
    ego = np.array(scene.ego_past)
    ego[-2, 2], ego[-1, 5] = -0.02, 0.7  # turning left at 0.2 rad/s, accelerating
    state = baselines.initial_ego_state(scene.replace(ego_past=ego), cfg=CFG)
    np.testing.assert_allclose([state.v, state.accel], [6.0, 0.7], rtol=1e-6)
    np.testing.assert_allclose(np.tan(state.steer) * 6.0 / VEHICLE.wheelbase, 0.2, rtol=1e-4)


# ------------------------------------------------------------------ PDM: scoring

def _metric_map(num_lanes):
    """The synthetic road as an independent MetricMap: straight lanes, 1.75 m half widths."""
    lanes = np.zeros((num_lanes, 50, 2), np.float32)
    lanes[..., 0] = np.linspace(LANE_START, LANE_END, 50)
    lanes[..., 1] = ((np.arange(num_lanes) - num_lanes // 2) * 3.5)[:, None]
    return MetricMap(lane_centerlines=lanes, lane_half_widths=np.full((num_lanes, 50), 1.75,
                                                                      np.float32),
                     lane_valid=np.ones((num_lanes, 50), bool),
                     lane_in_intersection=np.zeros(num_lanes, bool),
                     drivable_polygons=np.zeros((1, 4, 2), np.float32),
                     drivable_polygons_valid=np.zeros((1, 4), bool))


def test_scores_are_the_simulator_metrics_of_the_simulated_proposals():
    # A car crossing the road at x = 25 m (4 m/s, +y): fast proposals meet it, slow ones not.
    scene = _road_scene([(25.0, -12.0, 0.0, 4.0)], speed=10.0)
    result = _PDM(scene)
    t = np.arange(BASE.score_steps + 1) * CFG.scene.dt
    car = np.stack([np.full_like(t, 25.0), -12.0 + 4.0 * t, np.full_like(t, np.pi / 2), 0 * t,
                    np.full_like(t, 4.0), np.full_like(t, AGENT_LENGTH),
                    np.full_like(t, AGENT_WIDTH)], axis=-1)[None].astype(np.float32)
    lane_map = _metric_map(3)
    names = ("no_ego_at_fault_collisions", "drivable_area_compliance",
             "driving_direction_compliance", "time_to_collision_within_bound",
             "ego_is_comfortable")
    expected = {name: [] for name in names}
    for rows in np.asarray(result.simulated):
        rollout = Rollout(ego=rows, objects=car, object_types=np.zeros(1, np.int32),
                          objects_valid=np.ones((1, len(t)), bool), expert=rows[:, :3],
                          speed_limit=np.full(len(t), 15.0, np.float32),
                          speed_limit_valid=np.ones(len(t), bool), route=rows[:, :2],
                          route_valid=np.ones(len(t), bool), map=lane_map)
        values = evaluate_metrics(rollout, cfg=BASE.sim, names=names)
        for name in names:
            expected[name].append(float(values[name].value))
    for name in names:
        np.testing.assert_allclose(result.metrics[name], expected[name], err_msg=name)
    collided = np.asarray(expected["no_ego_at_fault_collisions"]) == 0.0
    assert collided.any() and not collided.all()  # both kinds occur
    # Progress: x gained on the straight centreline; the score formula on top.
    progress = np.asarray(result.simulated[:, -1, 0])
    np.testing.assert_allclose(result.metrics["progress"], progress, atol=0.02)
    multiplier = np.prod([expected[n] for n in names[:3]], axis=0)
    best = progress[multiplier > 0].max()
    ratio = np.minimum(np.maximum(progress, 2.0) / max(best, 2.0), 1.0)
    weighted = (5 * ratio + 5 * np.asarray(expected[names[3]])
                + 2 * np.asarray(expected[names[4]])) / 12
    np.testing.assert_allclose(result.scores, multiplier * weighted, atol=1e-3)
    assert int(result.best) == int(np.argmax(multiplier * weighted))
    assert not collided[int(result.best)]


def test_relative_progress_against_the_best_eligible_proposal():
    progress = jnp.asarray([10.0, 20.0, 40.0, 1.0, -3.0])
    eligible = jnp.asarray([True, True, False, True, True])
    np.testing.assert_allclose(baselines.relative_progress(progress, eligible, floor=2.0),
                               [0.5, 1.0, 1.0, 0.1, 0.0])
    # Nobody moves: every proposal scores max(p, 2) / 2 = 1.
    np.testing.assert_allclose(
        baselines.relative_progress(jnp.zeros(3), jnp.ones(3, bool), floor=2.0), 1.0)


def test_pdm_takes_the_free_offset_past_a_car_sticking_into_the_lane():
    car_x = 30.0
    result = _PDM(_road_scene([(car_x, 1.9, 0.0, 0.0)], speed=10.0))
    best = _chosen(result)
    assert _offset_of(best) == -1.0
    assert BASE.speed_fractions[best % len(BASE.speed_fractions)] == 1.0
    assert float(result.metrics["no_ego_at_fault_collisions"][best]) == 1.0
    passing = np.argmin(np.abs(np.asarray(result.plan[:, 0]) - car_x))
    np.testing.assert_allclose(result.plan[passing, 1], -1.0, atol=0.05)
    assert result.plan[-1, 0] > car_x + 20.0  # drove past it


def test_pdm_slows_down_behind_a_car_blocking_the_lane():
    car_x = 30.0
    result = _PDM(_road_scene([(car_x, 0.0, 0.0, 0.0)], speed=10.0))
    free = _PDM(_road_scene(speed=10.0))
    best = _chosen(result)
    assert float(result.metrics["no_ego_at_fault_collisions"][best]) == 1.0
    assert result.plan[-1, 0] + FRONT < car_x - 0.5 * AGENT_LENGTH  # stopped behind it
    assert result.plan[-1, 0] < free.plan[-1, 0] - 30.0
    ego = rear_axle_to_center_box(result.plan)
    car = jnp.asarray([car_x, 0.0, 0.0, AGENT_LENGTH, AGENT_WIDTH])
    assert not np.any(jax.vmap(lambda box: boxes_overlap(box, car))(ego))


def test_pdm_never_picks_a_colliding_proposal_when_a_safe_one_exists():
    crossing = _road_scene([(25.0, -12.0, 0.0, 4.0)], speed=10.0)
    scenes = [crossing] + [s.scene for s in synthetic_batch(7, 6)]
    mixed = 0
    for scene in scenes:
        result = _PDM(scene)
        collides = np.asarray(result.metrics["no_ego_at_fault_collisions"]) == 0.0
        mixed += int(collides.any() and not collides.all())
        if not collides.all():
            assert not collides[int(result.best)]
        assert result.scores[int(result.best)] == result.scores.max()
    assert mixed >= 1  # the check above was exercised


def test_pdm_marks_offsets_off_a_single_lane_road_as_not_drivable():
    result = _PDM(_road_scene(speed=10.0, num_lanes=1))
    # Independently: a simulated corner 0.3 m or more outside the lane strip |y| <= 1.75.
    corners = jax.vmap(jax.vmap(box_corners))(rear_axle_to_center_box(result.simulated[..., :3]))
    outside = np.maximum(np.abs(np.asarray(corners[..., 1])) - 1.75, 0.0).max(axis=(1, 2))
    drivable = np.asarray(result.metrics["drivable_area_compliance"]) == 1.0
    np.testing.assert_array_equal(drivable, outside < 0.3)
    lanes = len(BASE.speed_fractions)
    assert np.all(drivable[:lanes])  # the centreline proposals stay on the road
    assert np.sum(~drivable) >= 4  # the faster offset proposals leave it
    np.testing.assert_array_equal(result.scores[~drivable], 0.0)
    assert _offset_of(_chosen(result)) == 0.0


def test_pdm_needs_a_plan_long_enough_to_track_over_the_scored_horizon():
    short = replace(CFG, **{"scene.future_steps": 45})
    with pytest.raises(ValueError, match="future_steps=45 must be >= .* = 51"):
        baselines.pdm_closed_plan(_road_scene(), cfg=short)


def test_pdm_proposals_along_the_route_past_the_scene_lanes_are_drivable():
    """At 25 m/s the 4 s proposals run past the scene's lanes (they end at x = 80 m); the
    route centreline goes on, and following it is on the drivable area."""
    scene = _road_scene(speed=25.0)
    reach = float(np.asarray(scene.paths_valid[0]).sum()) * CFG.planner.path_spacing
    assert reach > 120.0  # the path covers the proposals
    result = _PDM(scene)
    lanes = len(BASE.speed_fractions)
    ends = np.asarray(result.simulated[:lanes, -1, 0])
    assert ends[-1] + FRONT > LANE_END + 2.0  # the fastest leaves the scene lanes behind
    np.testing.assert_array_equal(result.metrics["drivable_area_compliance"][:lanes], 1.0)
    best = _chosen(result)
    assert _offset_of(best) == 0.0
    assert BASE.speed_fractions[best % lanes] == 1.0


def test_centreline_strips_cover_the_path_every_metre_and_stop_at_its_end():
    spacing = CFG.planner.path_spacing
    path = _straight_path(0.0)
    valid = np.arange(len(path)) * spacing < 60.0
    line = baselines.Centreline(path=jnp.asarray(path), valid=jnp.asarray(valid), index=0,
                                stop_station=0.0)
    points, points_valid = baselines.centreline_strips(line, 50, spacing=spacing, length=150.0)
    assert points.shape == (4, 50, 2) and points_valid.shape == (4, 50)
    np.testing.assert_allclose(points[0, :, 0], np.arange(50.0), atol=1e-4)
    np.testing.assert_allclose(points[1, 0], points[0, -1])  # rows share their end point
    np.testing.assert_array_equal(np.asarray(points[..., 0])[np.asarray(points_valid)] < 60.0,
                                  True)
    assert int(points_valid.sum()) == 60 + 1  # 0 .. 59 m, the joint counted twice

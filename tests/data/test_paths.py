"""Reference paths: geometry, selection, fallbacks, bad input, and agreement with the stored
candidate trees of the shared nuPlan files."""
import time

import numpy as np
import pytest

from shared_data import NUPLAN_DIR, require
from dtpp_jax.config import PlannerConfig, SceneConfig
from dtpp_jax.data import path_search, polylines
from dtpp_jax.data import paths as P
from dtpp_jax.data.nuplan import load_nuplan_npz
from dtpp_jax.geometry import wrap_angle

SCENE, PLANNER = SceneConfig(), PlannerConfig()
SPACING = PLANNER.path_spacing


def build(polylines, successors=None, starts=None, ego=(0.0, 0.0, 0.0), obstacles=None,
          **kwargs):
    return P.build_paths_from_polylines(polylines, successors, starts, np.asarray(ego),
                                        obstacles, scene_cfg=SCENE, planner_cfg=PLANNER, **kwargs)


def line(start, end, num=50):
    return np.linspace(start, end, num)


def arc(center, radius, a0, a1, num=60):
    a = np.linspace(a0, a1, num)
    return np.stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)], -1)


def assert_well_formed(ref):
    """Fixed shapes, prefix masks, zero padding, ascending finite costs, consistent lengths."""
    assert ref.paths.shape == (SCENE.num_paths, SCENE.path_samples, 4)
    assert ref.paths.dtype == np.float32 and ref.valid.dtype == np.bool_
    assert ref.cost.shape == ref.length_m.shape == (SCENE.num_paths,)
    count = ref.valid.sum(axis=1)
    prefix = np.arange(SCENE.path_samples)[None, :] < count[:, None]
    np.testing.assert_array_equal(ref.valid, prefix)
    assert np.all(ref.paths[~ref.valid] == 0) and np.all(np.isfinite(ref.paths))
    rows = ref.valid[:, 0]
    assert rows[0], "there is always at least one path"
    assert np.all(rows[:-1] >= rows[1:]), "valid rows come first"
    assert np.all(np.isinf(ref.cost[~rows])) and np.all(np.isfinite(ref.cost[rows]))
    assert np.all(np.diff(ref.cost[rows]) >= 0)
    np.testing.assert_allclose(ref.length_m[rows], (count[rows] - 1) * SPACING, atol=1e-4)
    for p in np.flatnonzero(rows):
        xy = ref.paths[p, : count[p], :2].astype(np.float64)
        step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        # Resampled every 0.1 m of arc length (chords are a hair shorter on curves); float32
        # storage rounds far-from-origin world coordinates to a few ulp.
        ulp = float(np.spacing(np.float32(np.abs(xy).max())))
        np.testing.assert_allclose(step, SPACING, atol=2e-3 + 4 * ulp)


# ----------------------------------------------------------------------------- geometry


def test_straight_lane_through_ego():
    ref = build([line((-10.0, 0.0), (150.0, 0.0))])
    assert_well_formed(ref)
    assert ref.valid[:, 0].tolist() == [True, False, False]
    path = ref.paths[0][ref.valid[0]]
    np.testing.assert_allclose(path[0, :3], 0.0, atol=1e-6)
    np.testing.assert_allclose(path[:, 1:], 0.0, atol=1e-5)  # y, yaw, curvature
    assert ref.length_m[0] == pytest.approx(path_search.MAX_PATH_LENGTH_M, abs=0.11)
    assert ref.cost[0] == pytest.approx(0.0, abs=1e-6)


def test_offset_ego_joins_lane_smoothly():
    ego = (0.0, 1.2, 0.1)
    ref = build([line((-10.0, 0.0), (150.0, 0.0))], ego=ego)
    assert_well_formed(ref)
    path = ref.paths[0][ref.valid[0]].astype(np.float64)
    np.testing.assert_allclose(path[0, :2], ego[:2], atol=1e-5)  # starts at the ego...
    assert abs(wrap_angle(path[0, 2] - ego[2])) < 0.02  # ...along its heading
    joined = path[:, 0] >= max(path_search.JOIN_TARGETS_M) + 0.5
    np.testing.assert_allclose(path[joined, 1], 0.0, atol=0.02)  # on the lane after the join
    np.testing.assert_allclose(path[joined, 2], 0.0, atol=0.01)
    assert np.all(np.abs(np.diff(path[:, 2])) < 0.02), "no kink: heading changes smoothly"
    assert np.abs(path[:, 3]).max() < 0.2


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_circular_lane_curvature(sign):
    radius = 40.0
    lane = arc((0.0, sign * radius), radius, -sign * np.pi / 2, -sign * np.pi / 2 + sign * 3.0,
               num=200)
    ref = build([lane])
    assert_well_formed(ref)
    path = ref.paths[0][ref.valid[0]].astype(np.float64)
    inner = slice(int(max(path_search.JOIN_TARGETS_M) / SPACING) + 20, len(path) - 50)  # past the join
    np.testing.assert_allclose(path[inner, 3], sign / radius, rtol=0.05)
    dist = np.linalg.norm(path[:, :2] - np.array([0.0, sign * radius]), axis=1)
    np.testing.assert_allclose(dist, radius, atol=0.05)
    # Finite differences of the stored yaw give the stored curvature.
    dyaw = np.diff(np.unwrap(path[:, 2])) / SPACING
    np.testing.assert_allclose(dyaw[inner], path[inner, 3], atol=2e-3)


def test_heading_and_curvature_of_circle():
    radius = 12.0
    s = np.arange(0, 30.0, SPACING)
    xy = np.stack([radius * np.sin(s / radius), radius * (1 - np.cos(s / radius))], -1)
    yaw, kappa = polylines.heading_and_curvature(xy, SPACING)
    np.testing.assert_allclose(wrap_angle(yaw[:-1] - (s[:-1] + SPACING / 2) / radius), 0,
                               atol=1e-4)
    np.testing.assert_allclose(kappa, 1.0 / radius, rtol=1e-3)


def test_resample_and_smooth_keep_lines():
    points = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [3.0, 2.0]])
    out = polylines.resample_polyline(points, 0.1)
    assert len(out) == int((1 + np.sqrt(8)) / 0.1) + 1
    np.testing.assert_allclose(np.linalg.norm(np.diff(out, axis=0), axis=1), 0.1, atol=1e-9)
    straight = line((2.0, 1.0), (20.0, 7.0), 300)
    np.testing.assert_allclose(polylines.smooth_polyline(straight, 31), straight, atol=1e-9)


def test_world_frame_equivariance():
    """Rotating and shifting every input far from the origin moves the paths the same way."""
    lanes = [line((-10.0, 0.0), (40.0, 0.0)), arc((40.0, 30.0), 30.0, -np.pi / 2, 0.0),
             line((-10.0, 3.5), (110.0, 3.5))]
    obstacles = np.array([[25.0, 3.4]])
    ego = np.array([0.0, 0.6, 0.05])
    theta, shift = 0.7, np.array([51234.0, -32111.0])
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    moved = lambda xy: xy @ rot.T + shift  # noqa: E731
    here = build(lanes, ego=ego, obstacles=obstacles)
    there = build([moved(x) for x in lanes], ego=np.r_[moved(ego[:2]), ego[2] + theta],
                  obstacles=moved(obstacles))
    assert_well_formed(there)
    np.testing.assert_array_equal(here.valid, there.valid)
    np.testing.assert_allclose(here.cost, there.cost, rtol=1e-4)
    back = (there.paths[..., :2].astype(np.float64) - shift) @ rot
    np.testing.assert_allclose(back[here.valid], here.paths[..., :2][here.valid], atol=0.01)
    dyaw = wrap_angle(there.paths[..., 2] - here.paths[..., 2] - theta)[here.valid]
    np.testing.assert_allclose(dyaw, 0.0, atol=2e-3)
    np.testing.assert_allclose(there.paths[..., 3][here.valid], here.paths[..., 3][here.valid],
                               atol=2e-3)


# ----------------------------------------------------------------------------- selection


def _fork():
    """A lane into a fork: straight on (lane 1) or a right curve (lane 2)."""
    trunk = line((-10.0, 0.0), (30.0, 0.0))
    straight = line((30.0, 0.0), (130.0, 0.0))
    right = arc((30.0, -40.0), 40.0, np.pi / 2, np.pi / 2 - 2.2, 100)
    return [trunk, straight, right]


def test_fork_gives_two_paths_and_inferred_links_match_given():
    lanes = _fork()
    inferred = build(lanes)
    given = build(lanes, successors=[[1, 2], [], []])
    assert_well_formed(inferred)
    assert inferred.valid[:, 0].tolist() == [True, True, False]
    for field in ("paths", "valid", "cost", "length_m"):
        np.testing.assert_array_equal(getattr(inferred, field), getattr(given, field))
    ends = inferred.paths[np.arange(3), inferred.valid.sum(1) - 1, :2][:2]
    assert {int(np.round(e[1] < -5)) for e in ends} == {0, 1}  # one straight, one to the right
    # Without the links each lane stands alone: only the 40 m trunk is reachable.
    alone = build(lanes, successors=[[], [], []])
    assert alone.valid[:, 0].tolist() == [True, False, False]
    assert alone.length_m[0] < path_search.MIN_PATH_LENGTH_M


def test_route_preference_at_fork():
    lanes = _fork()
    ref = build(lanes, starts=[0], route_lanes=[0, 2])
    assert ref.valid[:, 0].tolist() == [True, False, False]
    end = ref.paths[0, ref.valid[0].sum() - 1]
    assert end[1] < -20.0, "the route turns right"


def test_start_candidates_restrict_start_lanes():
    ego_lane = line((-10.0, 0.0), (150.0, 0.0))
    left_lane = line((-10.0, 3.5), (150.0, 3.5))
    ref = build([ego_lane, left_lane], starts=[1])
    assert ref.valid[:, 0].tolist() == [True, False, False]
    assert ref.paths[0, 500, 1] == pytest.approx(3.5, abs=0.05)  # a lane change to the route
    both = build([ego_lane, left_lane])
    assert both.valid[:, 0].tolist() == [True, True, False]
    assert both.cost[1] - both.cost[0] > 1.0  # the lateral term prefers the ego's own lane


def test_obstacle_moves_path_to_free_lane():
    ego_lane = line((-10.0, 0.0), (150.0, 0.0))
    left_lane = line((-10.0, 3.5), (150.0, 3.5))
    free = build([ego_lane, left_lane])
    assert free.paths[0, 500, 1] == pytest.approx(0.0, abs=0.05)  # own lane first
    blocked = build([ego_lane, left_lane], obstacles=np.array([[40.0, 0.3], [-30.0, 3.5]]))
    assert_well_formed(blocked)
    assert blocked.paths[0, 500, 1] == pytest.approx(3.5, abs=0.05)
    assert blocked.paths[1, 500, 1] == pytest.approx(0.0, abs=0.05)
    assert blocked.cost[1] - blocked.cost[0] > path_search.OBSTACLE_WEIGHT - 2.0
    # The obstacle term is an indicator: the same cost difference from a second obstacle.
    twice = build([ego_lane, left_lane], obstacles=np.array([[40.0, 0.3], [70.0, 0.0]]))
    np.testing.assert_allclose(twice.cost, blocked.cost, rtol=1e-6)


def test_keeps_long_paths_and_drops_duplicates():
    long_lane = line((-10.0, 0.0), (150.0, 0.0))
    short_left = line((-10.0, 3.0), (30.0, 3.0))
    copy = long_lane.copy()
    ref = build([long_lane, short_left, copy])
    assert ref.valid[:, 0].tolist() == [True, False, False]
    only_short = build([short_left], ego=(0.0, 3.0, 0.0))
    assert only_short.valid[:, 0].tolist() == [True, False, False]
    assert only_short.length_m[0] == pytest.approx(30.0, abs=0.5)


def test_successor_loop_terminates():
    ring = [arc((0.0, 30.0), 30.0, -np.pi / 2 + k * np.pi / 2, k * np.pi / 2, 40)
            for k in range(4)]
    ref = build(ring, successors=[[1], [2], [3], [0]])
    assert_well_formed(ref)
    assert ref.length_m[0] == pytest.approx(path_search.MAX_PATH_LENGTH_M, abs=0.2)


@pytest.mark.parametrize("case", ["no_lanes", "far", "backwards", "degenerate"])
def test_fallback_straight_path(case):
    lanes = {"no_lanes": [], "far": [line((0.0, 30.0), (100.0, 30.0))],
             "backwards": [line((100.0, 0.0), (-10.0, 0.0))],
             "degenerate": [np.zeros((5, 2)), np.array([[1.0, 1.0]])]}[case]
    ego = (3.0, -2.0, 0.4)
    ref = build(lanes, ego=ego)
    assert_well_formed(ref)
    assert ref.valid[:, 0].tolist() == [True, False, False]
    path = ref.paths[0][ref.valid[0]].astype(np.float64)
    direction = np.array([np.cos(ego[2]), np.sin(ego[2])])
    offsets = (path[:, :2] - ego[:2]) @ np.array([-direction[1], direction[0]])
    np.testing.assert_allclose(offsets, 0.0, atol=1e-3)
    np.testing.assert_allclose(path[:, 2], ego[2], atol=1e-4)
    assert ref.length_m[0] == pytest.approx(path_search.MAX_PATH_LENGTH_M, abs=0.11)


def test_route_far_away_falls_back_to_any_lane():
    near, far = line((-10.0, 0.0), (150.0, 0.0)), line((-10.0, 50.0), (150.0, 50.0))
    ref = build([far, near], starts=[0])
    assert ref.paths[0, 300, 1] == pytest.approx(0.0, abs=0.05)


# ----------------------------------------------------------------------------- connectivity


def test_geometric_successors():
    a = line((0.0, 0.0), (10.0, 0.0))
    b = line((10.5, 0.0), (20.0, 0.0))  # 0.5 m gap, straight on
    c = arc((10.0, 20.0), 20.0, -np.pi / 2, 0.0)  # left turn from a's end
    d = line((10.0, 0.0), (10.0, -10.0))  # starts at a's end at 90 degrees
    e = line((30.0, 0.0), (40.0, 0.0))  # too far
    assert polylines.geometric_successors([a, b, c, d, e]) == [[1, 2], [], [], [], []]
    assert polylines.geometric_successors([a, b], max_gap=0.4) == [[], []]
    assert polylines.geometric_successors([a, d], max_heading_diff=np.pi / 2 + 0.01) == [[1], []]
    assert polylines.geometric_successors([a, a.copy()]) == [[], []]  # no self / copy links
    assert polylines.geometric_successors([]) == []
    assert polylines.geometric_successors([np.zeros((1, 2)), a]) == [[], []]


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("kwargs, pattern", [
    (dict(polylines=[np.zeros((5, 1))]), r"polylines\[0\] has shape \(5, 1\), expected \(N, 2\+\)"),
    (dict(polylines=[line((0, 0), (9, 0)), np.full((4, 2), np.nan)]),
     r"polylines\[1\] .*NaN or Inf"),
    (dict(ego=(0.0, 0.0)), r"ego_pose has shape \(2,\), expected \(3,\)"),
    (dict(ego=(0.0, np.inf, 0.0)), r"ego_pose contains NaN or Inf"),
    (dict(obstacles=np.zeros((3, 3))), r"obstacles has shape \(3, 3\), expected \(n, 2\)"),
    (dict(obstacles=np.array([[np.nan, 0.0]])), r"obstacles contains NaN or Inf"),
    (dict(successors=[[1]]), r"successors has 1 entries, expected one list per polyline \(2\)"),
    (dict(successors=[[5], []]), r"successors\[0\] holds lane indices \[5\] outside \[0, 2\)"),
    (dict(starts=[2]), r"start_candidates holds lane indices \[2\] outside \[0, 2\)"),
])
def test_bad_input(kwargs, pattern):
    args = dict(polylines=[line((0, 0), (50, 0)), line((50, 0), (100, 0))])
    args.update(kwargs)
    with pytest.raises(ValueError, match=pattern):
        build(args.pop("polylines"), **args)


# ----------------------------------------------------------------------------- nuPlan files


@pytest.fixture(scope="module")
def nuplan_records():
    files = sorted(require(NUPLAN_DIR).glob("*.npz"))
    return [load_nuplan_npz(f, build_paths=False) for f in files]


def _endpoint_gaps(ref, trees):
    """Distance (m) from each stored candidate's end point to the nearest valid path point."""
    points = ref.paths[..., :2][ref.valid].astype(np.float64)
    ends = trees[:, -1, :2].astype(np.float64)
    return np.sqrt(np.min(np.sum((ends[:, None] - points[None]) ** 2, -1), axis=1))


def test_paths_match_stored_first_stage_trees(nuplan_records):
    """The stored candidates ride on the original's reference path; ours should pass through
    their end points. Measured (ours): median 0.07 / 0.04 / 0.01 m, max 0.13 / 0.06 / 0.02 m.
    A path on the wrong lane or joining at the wrong place is off by metres (lane width 3.5 m);
    lane-point jitter (~0.1 m) and the 0.1 m sample grid explain the rest, hence 0.25 / 0.5 m."""
    for record in nuplan_records:
        ref = P.build_reference_paths(record.sample.scene, scene_cfg=SCENE, planner_cfg=PLANNER)
        assert_well_formed(ref)
        gaps = _endpoint_gaps(ref, record.first_stage_trees)
        print(f"{record.token}: first-stage end gap median {np.median(gaps):.3f} "
              f"max {gaps.max():.3f} m over {len(gaps)}")
        assert np.median(gaps) < 0.25 and gaps.max() < 0.5, record.path


def test_paths_match_stored_second_stage_trees_within_reach(nuplan_records):
    """8 s candidates, counting every point within our paths' reach (the feature files' lanes
    end where the original's map went on): median < 0.25 m, max < 0.5 m."""
    for record in nuplan_records:
        ref = P.build_reference_paths(record.sample.scene, scene_cfg=SCENE, planner_cfg=PLANNER)
        points = record.second_stage_trees[..., :2].reshape(-1, 2).astype(np.float64)
        reach = np.linalg.norm(points, axis=1) < ref.length_m.max() - 2.0
        path_points = ref.paths[..., :2][ref.valid].astype(np.float64)
        gaps = np.sqrt(np.min(np.sum((points[reach, None] - path_points[None]) ** 2, -1), 1))
        assert reach.mean() > 0.5
        assert np.median(gaps) < 0.25 and gaps.max() < 0.5, record.path


def test_nuplan_paths_start_at_ego_and_loader_fills_scene(nuplan_records):
    record = load_nuplan_npz(require(NUPLAN_DIR) / "us-ma-boston_e965b4e6be5f50ac.npz")
    scene = record.sample.scene
    assert scene.paths_valid[0, 0] and scene.paths.shape == (3, 1500, 4)
    np.testing.assert_allclose(scene.paths[scene.paths_valid[:, 0], 0, :2], 0.0, atol=1e-5)
    assert scene.paths_valid[0].sum() * SPACING >= path_search.MIN_PATH_LENGTH_M


def test_nuplan_without_route_or_lanes(nuplan_records):
    """No route: the map lanes near the ego serve; no lanes at all: the straight fallback."""
    scene = nuplan_records[0].sample.scene
    with_route = P.build_reference_paths(scene, scene_cfg=SCENE, planner_cfg=PLANNER)
    no_route = scene.replace(route_lanes_valid=np.zeros_like(scene.route_lanes_valid))
    ref = P.build_reference_paths(no_route, scene_cfg=SCENE, planner_cfg=PLANNER)
    assert_well_formed(ref)
    np.testing.assert_allclose(ref.paths[0, :600, :2], with_route.paths[0, :600, :2], atol=0.05)
    bare = no_route.replace(lanes_valid=np.zeros_like(scene.lanes_valid))
    ref = P.build_reference_paths(bare, scene_cfg=SCENE, planner_cfg=PLANNER)
    assert_well_formed(ref)
    assert ref.valid[:, 0].tolist() == [True, False, False]
    np.testing.assert_allclose(ref.paths[0][ref.valid[0]][:, 1:3], 0.0, atol=1e-5)


def test_path_building_speed(nuplan_records):
    """Well under 50 ms per scene (measured ~8-15 ms on the 2-core dev machine); the bound
    here is loose because the CPU is shared."""
    scenes = [r.sample.scene for r in nuplan_records]
    timings = []
    for _ in range(3):
        for scene in scenes:
            start = time.perf_counter()
            P.build_reference_paths(scene, scene_cfg=SCENE, planner_cfg=PLANNER)
            timings.append(time.perf_counter() - start)
    print(f"path building: median {1e3 * np.median(timings):.1f} ms per scene")
    assert np.median(timings) < 0.1


def _route_fork():
    """Approach lane 0 to a fork at (0, 0): a short straight connector 1 then lane 4 (off the
    route), or the left turn 2 (radius 15 m) then lane 3 north: the route (0, 1, 2, 3) holds
    both connectors, as when the ego's box touched both at the fork."""
    lanes = [line((-60.0, 0.0), (0.0, 0.0)), line((0.0, 0.0), (15.0, 0.0), 20),
             arc((0.0, 15.0), 15.0, -np.pi / 2, 0.0), line((15.0, 15.0), (15.0, 160.0), 100),
             line((15.0, 0.0), (160.0, 0.0), 100)]
    successors = [[1, 2], [4], [3], [], []]
    return lanes, successors, [0, 1, 2, 3]


def test_route_first_ranks_the_path_along_the_route_lanes_first():
    lanes, successors, route = _route_fork()
    ego = (-10.0, 0.0, 0.0)
    plain = build(lanes, successors, route, ego=ego, route_lanes=route)
    ranked = build(lanes, successors, route, ego=ego, route_lanes=route, route_first=True)
    assert_well_formed(ranked)
    end = lambda ref, p: ref.paths[p, ref.valid[p]][-1, :2]  # noqa: E731
    # On curvature alone the straight way wins; route first, the turn the route takes leads.
    assert abs(end(plain, 0)[1]) < 1.0 and end(ranked, 0)[1] > 50.0
    # The straight path stays as an alternative, at most the full off-route weight dearer.
    assert abs(end(ranked, 1)[1]) < 1.0
    assert 0.0 < ranked.cost[1] - plain.cost[0] <= path_search.OFF_ROUTE_WEIGHT + 1e-4
    # Without route lanes the option changes nothing.
    np.testing.assert_array_equal(build(lanes, successors, None, ego=ego, route_first=True).paths,
                                  build(lanes, successors, None, ego=ego).paths)


def test_off_route_metres_count_from_the_first_lane_off_the_route():
    lengths = np.array([50.0, 30.0, 40.0, 200.0])
    assert path_search.off_route_m([0, 1, 2], 20.0, lengths, {0, 1, 2}) == 0.0
    assert path_search.off_route_m([0, 1, 2], 20.0, lengths, {0, 1}) == pytest.approx(40.0)  # 50 .. 90
    assert path_search.off_route_m([0, 3], 20.0, lengths, {0}) == pytest.approx(
        path_search.MAX_PATH_LENGTH_M - 20)
    assert path_search.off_route_m([0], 20.0, lengths, set()) == pytest.approx(20.0)

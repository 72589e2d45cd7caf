"""Drivable map of the closed-loop metrics: lane half widths from the source (Waymo `width`,
nuScenes lane polygons, SUMO `lane_width_m`) placed at the right lane points of a SimScenario,
road corridors (lanes widened to the road edges) as drivable polygons, their use by
rollout.metric_map, and log replay's drivable-area compliance on the shared real scenes.

Road (map frame, offset to large coordinates): lane 'main' along +x at y = 0 from x = -100 to
200 (points every 0.5 m, with one repeated point), lane 'left' at y = 3.5, road edges at
y = -3 and y = 6 (Waymo-style polylines or one nuScenes-style closed outline).
"""
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shared_data import SCENARIONET_DIR, require
from dtpp_jax.config import SceneConfig
from dtpp_jax.config_sim import WorldConfig
from dtpp_jax.data import scenarionet as sn
from dtpp_jax.sim import drivable_map as dm
from dtpp_jax.sim import rollout, world as W, world_builder
from dtpp_jax.sim.metrics import drivable, map_queries

BASE = np.array([5000.3, -2000.7])
H = SceneConfig().history_steps
STEPS = 101
CFG = WorldConfig(max_objects=4, max_lanes=4, lane_points=700, max_crosswalks=1,
                    path_samples=1500, route_points=400, max_drivable_polygons=512)


def _main_line():
    x = np.arange(-100.0, 200.0 + 1e-9, 0.5)
    x = np.insert(x, 10, x[10])  # a repeated point: dropped by the loader, widths must follow
    return BASE + np.c_[x, np.zeros_like(x)]


def _main_width(line):
    """(N_raw, 2) left/right distances: 2.0 / 1.0 before x = 0, 0 (unknown) on 0 <= x < 50,
    2.5 / 2.5 beyond."""
    x = line[:, 0] - BASE[0]
    width = np.where((x < 0)[:, None], [2.0, 1.0], [2.5, 2.5])
    return np.where(((x >= 0) & (x < 50))[:, None], 0.0, width)


def road_scenario(edges="waymo", widths=True):
    """Ego centre drives along 'main' at 8 m/s from x = -20; optional source widths and road
    edges ('waymo' polylines, 'nuscenes' closed outline, None)."""
    t = np.arange(STEPS) * 0.1
    xy = BASE + np.c_[-20.0 + 8.0 * t, np.zeros(STEPS)]
    ego = {"type": "VEHICLE", "state": {
        "position": np.c_[xy, np.zeros(STEPS)], "heading": np.zeros(STEPS),
        "velocity": np.tile([8.0, 0.0], (STEPS, 1)), "valid": np.ones(STEPS, bool),
        "length": np.full(STEPS, 4.5), "width": np.full(STEPS, 2.0)}}
    main = {"type": "LANE_SURFACE_STREET", "polyline": _main_line(), "entry_lanes": [],
            "exit_lanes": []}
    if widths:
        main["width"] = _main_width(main["polyline"])
    left_x = np.arange(-100.0, 200.0 + 1e-9, 1.0)
    left = {"type": "LANE_SURFACE_STREET", "polyline": BASE + np.c_[left_x, np.full_like(
        left_x, 3.5)], "entry_lanes": [], "exit_lanes": []}
    if widths:
        left["lane_width_m"] = 3.0
    features = {"main": main, "left": left}
    span = np.array([-120.0, 220.0])
    if edges == "waymo":
        for name, y in (("kerb_right", -3.0), ("kerb_left", 6.0)):
            features[name] = {"type": "ROAD_EDGE_BOUNDARY",
                              "polyline": np.c_[BASE + np.c_[span, [y, y]], np.zeros(2)]}
    elif edges == "nuscenes":
        ring = BASE + np.array([[span[0], -3.0], [span[1], -3.0], [span[1], 6.0],
                                [span[0], 6.0], [span[0], -3.0]])
        features["boundary_0"] = {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": ring}
    return {"id": "road", "version": "test", "length": STEPS, "tracks": {"ego": ego},
            "dynamic_map_states": {}, "map_features": features,
            "metadata": {"sdc_id": "ego", "dataset": "waymo", "ts": t}}


def _world(scenario, cfg=CFG):
    return world_builder.sim_scenario_from_scenarionet(scenario, num_steps=60, t0=20, cfg=cfg)


def _row(world, lane_id, scenario):
    prep = sn.prepare_scenario(scenario)
    return int(np.flatnonzero(world.lane_index == prep.lanes.ids.index(lane_id))[0])


# ------------------------------------------------------------------------------ lane widths


def test_source_widths_land_on_the_right_lane_points():
    scenario = road_scenario()
    world = _world(scenario)
    main, left = _row(world, "main", scenario), _row(world, "left", scenario)
    valid = world.lanes_valid[main]
    assert valid.sum() == 601  # 602 raw points, the repeated one dropped
    x = np.round(2.0 * (world.lanes[main, valid, 0] + world.origin[0] - BASE[0])) / 2.0
    half, known = world.lane_half_widths[main, valid], world.lane_half_width_known[main, valid]
    # Mean of left/right distances; 0/0 is unknown and holds the default.
    np.testing.assert_allclose(half[x < 0], 1.5, atol=1e-6)
    np.testing.assert_allclose(half[x >= 50], 2.5, atol=1e-6)
    np.testing.assert_allclose(half[(x >= 0) & (x < 50)], dm.DEFAULT_HALF_WIDTH_M)
    np.testing.assert_array_equal(known, (x < 0) | (x >= 50))
    # SUMO-style lane_width_m: half of it at every point.
    np.testing.assert_allclose(world.lane_half_widths[left, world.lanes_valid[left]], 1.5)
    assert world.lane_half_width_known[left, world.lanes_valid[left]].all()
    # Padding rows: unknown, default (the metrics need widths > 0 everywhere).
    pad = world.lane_index < 0
    assert not world.lane_half_width_known[pad].any()
    np.testing.assert_allclose(world.lane_half_widths[pad], dm.DEFAULT_HALF_WIDTH_M)


def test_resampled_lane_keeps_its_widths_by_arc_length():
    scenario = road_scenario()
    world = _world(scenario, dataclasses.replace(CFG, lane_points=301))
    main = _row(world, "main", scenario)
    assert W.truncation_report(world)["lane_points"] == 1
    x = world.lanes[main, :, 0] + world.origin[0] - BASE[0]  # 301 points, 1 m apart
    half, known = world.lane_half_widths[main], world.lane_half_width_known[main]
    np.testing.assert_allclose(half[x < -0.5], 1.5, atol=1e-6)
    np.testing.assert_allclose(half[x > 50.5], 2.5, atol=1e-6)
    np.testing.assert_array_equal(known[(x > 0.5) & (x < 49.5)], False)
    # unknown samples hold exactly the default: known widths are not blended into them
    np.testing.assert_allclose(half[~known & world.lanes_valid[main]], dm.DEFAULT_HALF_WIDTH_M)


def test_nuscenes_lane_polygon_gives_the_half_width():
    line = np.c_[np.arange(0.0, 30.0, 1.0), np.zeros(30)]
    polygon = np.array([[-0.5, -1.2], [30.0, -1.2], [30.0, 2.2], [-0.5, 2.2]])
    half, known = dm.lane_half_widths({"polyline": line, "polygon": polygon}, line)
    np.testing.assert_allclose(half, 1.7, atol=1e-9)  # (2.2 + 1.2) / 2
    assert known.all()
    # A polygon side farther than the cap is not the lane's: the near side alone counts.
    wide = polygon * [1.0, 1.0] + [[0, 0], [0, 0], [0, 8.0], [0, 8.0]]
    half, known = dm.lane_half_widths({"polyline": line, "polygon": wide}, line)
    np.testing.assert_allclose(half, 1.2, atol=1e-9)
    # No width source: unknown.
    half, known = dm.lane_half_widths({"polyline": line}, line)
    assert not known.any() and np.all(half == dm.DEFAULT_HALF_WIDTH_M)


@pytest.mark.parametrize("width, message", [
    (np.ones((5, 2)), r"\['width'\] has shape \(5, 2\), expected \(602, 2\)"),
    (np.full((602, 2), np.nan), "NaN or Inf"),
    (-np.ones((602, 2)), "negative"),
])
def test_malformed_widths_are_rejected_naming_the_feature(width, message):
    scenario = road_scenario()
    scenario["map_features"]["main"]["width"] = width
    with pytest.raises(ValueError, match=message) as err:
        _world(scenario)
    assert "map_features['main']" in str(err.value)


# ------------------------------------------------------------------------------ ray casts


def test_ray_distances_first_crossing_or_cap():
    square = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0], [0.0, 0.0]])
    origins = np.array([[1.0, 1.0], [1.0, 1.0], [1.0, 1.0], [10.0, 1.0], [1.0, 1.0]])
    directions = np.array([[1.0, 0.0], [0.0, -1.0], [-np.sqrt(0.5), np.sqrt(0.5)],
                           [1.0, 0.0], [0.0, 1.0]])
    out = dm.ray_distances(origins, directions, square[:-1], square[1:], cap=2.5)
    np.testing.assert_allclose(out, [2.5, 1.0, np.sqrt(2.0), 2.5, 2.5], atol=1e-12)
    # Crossing at 3 (cap 5): the first of two crossings along the ray.
    out = dm.ray_distances(origins[:1], directions[:1], square[:-1], square[1:], cap=5.0)
    np.testing.assert_allclose(out, [3.0])


# ------------------------------------------------------------------------------ corridors


@functools.partial(jax.jit, static_argnames="half_width")
def _queries(world, ego_xy, points, half_width=1.75):
    """metric_map of an ego path (P, 2), its lane rows, and for points (8, 2): the distance
    outside the drivable area (8,) and the gaps to each lane's edge (8, K)."""
    lane_map, rows = rollout.metric_map(world, ego_xy, half_width=half_width)
    return (lane_map, rows, map_queries.distance_outside_drivable(points, lane_map),
            map_queries.lane_gaps(points, lane_map))


def _ask(world, points, half_width=1.75):
    """_queries along 'main' from x = -20 to 30 for up to 8 points (x, y road frame)."""
    path = np.c_[np.linspace(-20.0, 30.0, 60), np.zeros(60)] + BASE - world.origin
    padded = np.zeros((8, 2))
    padded[: len(points)] = points
    out = _queries(world, path, padded + BASE - world.origin, half_width=half_width)
    lane_map, rows, outside, gaps = jax.device_get(out)
    return lane_map, rows, outside[: len(points)], gaps[: len(points)]


@pytest.mark.parametrize("edges", ["waymo", "nuscenes"])
def test_corridors_make_the_road_between_edges_drivable(edges):
    scenario = road_scenario(edges=edges, widths=False)
    world = _world(scenario)
    assert world.drivable_polygons_valid[:, 0].sum() > 0
    lateral = np.array([-2.5, 0.0, 2.4, 5.0, 5.9, -3.8, 7.5, -10.0])
    _, _, outside, gaps = _ask(world, np.c_[np.full(len(lateral), 10.0), lateral])
    # Between the kerbs (-3, 6): drivable, though -2.5 and 5.9 are off both 1.75 m strips.
    np.testing.assert_array_equal(outside[:5], 0.0)
    strips = gaps.min(axis=-1)
    assert strips[0] > 0.5 and strips[4] > 0.5
    # Beyond a kerb: outside by the distance to it.
    np.testing.assert_allclose(outside[5:], [0.8, 1.5, 7.0], atol=1e-3)


def test_without_road_edges_only_the_lane_strips_are_drivable():
    world = _world(road_scenario(edges=None, widths=False))
    assert not world.drivable_polygons_valid.any()
    _, _, outside, _ = _ask(world, np.array([[10.0, -2.5], [10.0, 1.0]]))
    np.testing.assert_allclose(outside, [0.75, 0.0], atol=1e-4)


def test_corridor_truncation_keeps_the_nearest_and_counts_the_rest():
    scenario = road_scenario()
    full = _world(scenario)
    small = _world(scenario, dataclasses.replace(CFG, max_drivable_polygons=10))
    total = int(full.drivable_polygons_valid[:, 0].sum())
    assert W.truncation_report(small)["drivable_polygons"] == total - 10
    assert W.truncation_report(full)["drivable_polygons"] == 0
    kept = small.drivable_polygons[small.drivable_polygons_valid[:, 0]]
    driven = full.ego_log[full.ego_valid & (np.arange(len(full.ego_valid)) >= 21), :2]

    def distance(quads):
        middle = quads.mean(axis=1)
        return np.min(np.linalg.norm(middle[:, None] - driven[None], axis=-1), axis=1)

    everything = full.drivable_polygons[full.drivable_polygons_valid[:, 0]]
    assert distance(kept).max() <= np.sort(distance(everything))[9] + 1e-3


def test_metric_map_gathers_widths_with_the_lanes_and_falls_back():
    scenario = road_scenario()
    world = _world(scenario)
    # A point 2.2 m right of 'main' at x = 60 lies in its 2.5 m strip; at x = 20 (unknown
    # width, fallback 1.1 m) it does not.
    lane_map, rows, _, gaps = _ask(world, np.array([[60.0, -2.2], [20.0, -2.2]]), 1.1)
    for slot, row in enumerate(rows):
        if row < 0:
            continue
        expected = np.where(world.lane_half_width_known[row], world.lane_half_widths[row], 1.1)
        np.testing.assert_allclose(np.asarray(lane_map.lane_half_widths[slot]), expected)
    main = _row(world, "main", scenario)
    assert main in rows.tolist()
    np.testing.assert_array_equal(np.asarray(lane_map.drivable_polygons),
                                  world.drivable_polygons)
    gaps = gaps[:, list(rows).index(main)]
    assert gaps[0] < 0.0 < gaps[1]


def test_stack_and_validate_cover_the_new_fields():
    world = _world(road_scenario())
    stacked = W.stack_scenarios([world, world])
    assert stacked.drivable_polygons.shape == (2, 512, 4, 2)
    assert stacked.lane_half_widths.shape == (2, 4, 700)
    bad = world.replace(lane_half_widths=world.lane_half_widths[:, :10])
    with pytest.raises(ValueError, match="'lane_half_widths' has shape"):
        bad.validate()
    with pytest.raises(ValueError, match="'lane_half_widths' has values <= 0"):
        world.replace(lane_half_widths=np.zeros_like(world.lane_half_widths)).validate()
    with pytest.raises(ValueError, match="'drivable_polygons' contains NaN"):
        world.replace(drivable_polygons=np.full_like(world.drivable_polygons, np.nan)).validate()


# ------------------------------------------------------------------------------ shared scenes


def _logged_compliance(world):
    """drivable_area_compliance of the logged ego path itself (the log as the rollout; steps
    past the log filled at constant velocity, as the simulator's expert)."""
    t0 = H  # world step of t0 (the builder's rule)
    poses, _ = rollout.filled_ego_log(world, 0)
    ego = jnp.concatenate([poses[t0:], jnp.zeros((poses.shape[0] - t0, 3))], axis=-1)
    ro = rollout.build_rollout(world, ego, world.objects[:, t0:], world.objects_valid[:, t0:],
                               poses[t0:])
    return drivable.drivable_area_compliance(ro).value


@pytest.fixture(scope="module")
def shared_worlds():
    folder = require(SCENARIONET_DIR)
    worlds = []
    for file in sorted(folder.rglob("*.pkl")):
        prep = sn.prepare_scenario(sn.load_scenario(file), source=str(file))
        if prep.sdc_id is None or prep.steps - 20 < 31:
            continue
        steps = min(150, prep.steps - 21)
        worlds.append(world_builder.sim_scenario_from_scenarionet(prep, num_steps=steps, t0=20))
    if not worlds:
        pytest.skip(f"no scenario with a recorded ego under {folder}")
    return worlds


def _bare(world):
    """The world with 1.75 m strips alone: no source widths, no drivable polygons (host side,
    so the jitted metric sees them as inputs, not constants)."""
    return world.replace(lane_half_width_known=np.zeros_like(world.lane_half_width_known),
                         drivable_polygons_valid=np.zeros_like(world.drivable_polygons_valid))


def test_logged_ego_stays_on_the_drivable_area_of_the_real_scenes(shared_worlds):
    compliance = jax.jit(_logged_compliance)
    passed = np.array([float(compliance(w)) for w in shared_worlds])
    constant = np.array([float(compliance(_bare(w))) for w in shared_worlds])
    # Measured on the 23 shared scenes: 23 pass with the source widths and road corridors,
    # 15 with 1.75 m strips alone.
    assert passed.mean() >= 0.9, passed
    assert passed.sum() >= constant.sum() + 5, (passed, constant)


def test_non_scalar_sumo_lane_width_is_rejected_naming_the_key():
    line = np.c_[np.arange(0.0, 10.0, 1.0), np.zeros(10)]
    with pytest.raises(ValueError, match=r"lane 7\['lane_width_m'\] has shape \(2,\)"):
        dm.lane_half_widths({"polyline": line, "lane_width_m": [3.0, 3.2]}, line, where="lane 7")
    half, known = dm.lane_half_widths({"polyline": line, "lane_width_m": 3.2}, line)
    assert known.all() and np.allclose(half, 1.6)

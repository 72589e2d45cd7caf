"""Ego-tests: which recorded vehicles can be the closed-loop ego (validity, motion, t0 and
length), deterministic order and cap, the world built in that vehicle's frame with the SDC
as an ordinary object, and scenario-type tags from the map and log."""
import numpy as np
import pytest

from dtpp_jax.config import SceneConfig
from dtpp_jax.data import scenario_format
from dtpp_jax.data import scenarionet as sn
from dtpp_jax.eval import ego_tests as E
from dtpp_jax.sim import world_builder
from ego_builders import BASE, STEPS, T, lane as _lane, road_tracks as _road_tracks, \
    scenario as _scenario, straight as _straight, track as _track

H = SceneConfig().history_steps


@pytest.fixture(scope="module")
def road():
    return sn.prepare_scenario(_scenario(_road_tracks()), source="road.pkl")


def test_ego_window_first_long_enough_run_and_buckets():
    assert E.ego_window(np.ones(201, bool), history_steps=H) == (20, 150)
    valid = np.ones(201, bool)
    valid[31:36] = False  # first run of 31 steps is too short for 21 + 60
    assert E.ego_window(valid, history_steps=H) == (56, 100)  # 144 left -> bucket 100
    assert E.ego_window(np.ones(80, bool), history_steps=H) is None  # 59 < 60 steps
    assert E.ego_window(np.ones(91, bool), history_steps=H) == (20, 70)  # Waymo: 9.1 s
    assert [E.bucket_steps(n) for n in (200, 149, 99, 69, 59)] == [150, 100, 70, 60, 0]
    assert E.bucket_steps(200, max_steps=40) == 40 and E.bucket_steps(30, max_steps=40) == 0
    assert E.ego_window(np.ones(101, bool), history_steps=H, min_steps=40,
                        max_steps=40) == (20, 40)


def test_vehicles_are_chosen_by_validity_motion_and_type(road):
    tests, reason = E.select_egos(road, file="road.pkl", max_per_scene=0, history_steps=H)
    assert reason == ""
    by_id = {t.ego_id: t for t in tests}
    assert set(by_id) == {"ego", "a", "late", "gappy"}  # not parked, short, or the walker
    assert tests[0].ego_id == "ego" and tests[0].is_sdc
    assert (by_id["a"].t0, by_id["a"].steps) == (20, 150)
    assert (by_id["late"].t0, by_id["late"].steps) == (60, 100)
    assert (by_id["gappy"].t0, by_id["gappy"].steps) == (56, 100)
    assert by_id["a"].test_id == "synthetic/a" and not by_id["a"].is_sdc


def test_order_is_deterministic_and_independent_of_track_order(road):
    tracks = _road_tracks()
    shuffled = {k: tracks[k] for k in reversed(list(tracks))}
    other = sn.prepare_scenario(_scenario(shuffled), source="road.pkl")
    first, _ = E.select_egos(road, file="road.pkl", history_steps=H)
    second, _ = E.select_egos(other, file="road.pkl", history_steps=H)
    assert [t.ego_id for t in first] == [t.ego_id for t in second]
    capped, _ = E.select_egos(road, file="road.pkl", max_per_scene=2, history_steps=H)
    assert [t.ego_id for t in capped] == [t.ego_id for t in first[:2]]
    assert capped[0].is_sdc


def test_sdc_mode_and_scenes_without_sdc(road):
    tests, _ = E.select_egos(road, file="road.pkl", mode="sdc", history_steps=H)
    assert [t.ego_id for t in tests] == ["ego"]
    drone = sn.prepare_scenario(_scenario(_road_tracks(), sdc=None), source="drone.pkl")
    none, reason = E.select_egos(drone, file="drone.pkl", mode="sdc", history_steps=H)
    assert none == [] and "sdc_id" in reason
    some, _ = E.select_egos(drone, file="drone.pkl", mode="vehicles", history_steps=H)
    assert "ego" in {t.ego_id for t in some} and not any(t.is_sdc for t in some)
    with pytest.raises(ValueError, match="ego mode"):
        E.select_egos(road, file="road.pkl", mode="everyone")


def test_world_is_in_the_chosen_vehicles_frame_with_the_sdc_as_an_object(road):
    test = next(t for t in E.select_egos(road, file="road.pkl", history_steps=H)[0]
                if t.ego_id == "late")
    world = world_builder.sim_scenario_from_scenarionet(road, num_steps=test.steps, t0=test.t0,
                                                        ego_id="late")
    k = road.tracks.ids.index("late")
    rear = road.tracks.xy[k, test.t0] - scenario_format.REAR_AXLE_OFFSET_M * np.array([1.0, 0.0])
    np.testing.assert_allclose(np.asarray(world.ego_log)[H, :2] + world.origin, rear, atol=1e-3)
    assert np.asarray(world.ego_valid)[1:H + 1].all()  # the full 2 s history: t0 - 20 .. t0
    sdc = road.tracks.ids.index("ego")
    rows = np.flatnonzero(np.asarray(world.object_track) == sdc)
    assert len(rows) == 1  # the recorded SDC is an ordinary, log-replayed object
    np.testing.assert_allclose(np.asarray(world.objects)[rows[0], H, :2] + world.origin,
                               road.tracks.xy[sdc, test.t0], atol=1e-3)
    assert k not in np.asarray(world.object_track)  # the ego is never its own obstacle


def _tags(tracks, features=None, ego="ego", name="synthetic"):
    prep = sn.prepare_scenario(_scenario(tracks, features, name=name), source="tags.pkl")
    test = next(t for t in E.select_egos(prep, file="tags.pkl", max_per_scene=0,
                                         history_steps=H)[0] if t.ego_id == ego)
    world = world_builder.sim_scenario_from_scenarionet(prep, num_steps=test.steps, t0=test.t0,
                                                        ego_id=ego)
    return E.scenario_tags(world, test.steps, scenario_id=name)


def test_tags_following_and_free_driving():
    free = _tags({"ego": _track("VEHICLE", _straight(0, 0, 8.0))})
    assert free == ("free_driving",)
    follow = _tags({"ego": _track("VEHICLE", _straight(0, 0, 8.0)),
                    "lead": _track("VEHICLE", _straight(20, 0, 8.0))})
    assert E.primary_type(follow) == "following"


def test_tags_left_turn_and_near_static_start():
    radius = 30.0
    angle = np.clip((T - 2.0) * 8.0 / radius, 0.0, np.pi / 2)  # straight 2 s, then a left arc
    xy = BASE + np.c_[radius * np.sin(angle) + np.minimum(T - 2.0, 0) * 8.0,
                      radius * (1 - np.cos(angle))]
    after = angle >= np.pi / 2
    t_end = T[np.argmax(after)]
    xy[after] = BASE + np.c_[np.full(after.sum(), radius), radius + 8.0 * (T[after] - t_end)]
    s = np.linspace(0, np.pi / 2, 60)
    arc = BASE + np.c_[radius * np.sin(s), radius * (1 - np.cos(s))]
    features = {"in": _lane(BASE + np.c_[np.arange(-150.0, 0.5, 1.0), np.zeros(151)]),
                "arc": _lane(arc),
                "out": _lane(BASE + np.c_[np.full(150, radius), radius + np.arange(150.0)])}
    tags = _tags({"ego": _track("VEHICLE", xy)}, features)
    assert "left_turn" in tags and "right_turn" not in tags
    mirrored = {"ego": _track("VEHICLE", BASE + (xy - BASE) * [1, -1])}
    flipped = {k: _lane(BASE + (np.asarray(f["polyline"]) - BASE) * [1, -1])
               for k, f in features.items()}
    assert "right_turn" in _tags(mirrored, flipped)
    starting = BASE + np.c_[0.5 * 1.5 * np.maximum(T - 2.0, 0) ** 2, np.zeros(STEPS)]
    assert E.primary_type(_tags({"ego": _track("VEHICLE", starting)})) == "near_static_start"


def test_tags_pedestrian_on_the_way_and_roundabout_by_name():
    crossing = BASE + np.c_[np.full(STEPS, 60.0), np.linspace(-4, 4, STEPS)]
    tags = _tags({"ego": _track("VEHICLE", _straight(0, 0, 8.0)),
                  "walker": _track("PEDESTRIAN", crossing, size=(0.5, 0.5))})
    assert E.primary_type(tags) == "pedestrian_crossing"
    aside = BASE + np.c_[np.full(STEPS, 60.0), np.full(STEPS, -15.0)]
    assert "pedestrian_crossing" not in _tags(
        {"ego": _track("VEHICLE", _straight(0, 0, 8.0)),
         "walker": _track("PEDESTRIAN", aside, size=(0.5, 0.5))})
    assert "roundabout" in _tags({"ego": _track("VEHICLE", _straight(0, 0, 8.0))},
                                 name="sd_sumo_roundabout_3")


def test_primary_type_follows_the_priority_order():
    assert E.primary_type(("following", "left_turn")) == "left_turn"
    with pytest.raises(ValueError, match="scenario type"):
        E.primary_type(("flying",))

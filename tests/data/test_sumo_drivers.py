"""SUMO recorded drivers drive like careful experts; the exported map keeps short, connected
lanes. The checker (dtpp_jax.data.sumo.quality) is tested on constructed scenes first."""
import numpy as np
import pytest

from dtpp_jax.data.sumo import quality
from dtpp_jax.data.sumo.map_features import MAX_LANE_PIECE_M, split_polyline
from dtpp_jax.data.sumo.scenario import kinematic_heading

T_SMALL = 3


def _track(xy, yaw, speed, length=4.5, width=1.8, kind="VEHICLE"):
    xy = np.broadcast_to(np.asarray(xy, np.float32), (T_SMALL, 2))
    velocity = speed * np.stack([np.cos(yaw), np.sin(yaw)])
    return {"type": kind, "state": {
        "position": np.concatenate([xy, np.zeros((T_SMALL, 1), np.float32)], 1),
        "heading": np.full(T_SMALL, yaw, np.float32),
        "velocity": np.tile(velocity.astype(np.float32), (T_SMALL, 1)),
        "valid": np.ones(T_SMALL, bool), "length": np.full(T_SMALL, length, np.float32),
        "width": np.full(T_SMALL, width, np.float32)}}


def _straight_lane(limit_kmh):
    line = np.stack([np.linspace(-50, 150, 401), np.zeros(401), np.zeros(401)], -1)
    return {"0": {"type": "LANE_SURFACE_STREET", "polyline": line.astype(np.float32),
                  "speed_limit_kmh": limit_kmh}}


def test_quality_checker_on_constructed_scene():
    tracks = {"follower": _track([0.0, 0.0], 0.0, 10.0), "leader": _track([19.5, 0.3], 0.0, 12.0),
              "oncoming": _track([40.0, 3.5], np.pi, 10.0),
              "touching": _track([60.0, 6.0], 0.1, 0.0), "touched": _track([63.0, 6.5], 0.0, 0.0)}
    result = quality.driving_quality({"tracks": tracks,
                                      "map_features": _straight_lane(11.0 * 3.6)})
    # leader 19.5 m ahead, boxes 4.5 m long: 15 m bumper gap at 10 m/s; the leader has none
    # (the oncoming car drives the other way, the touching pair stands still)
    np.testing.assert_allclose(result.time_gaps_s, [1.5] * T_SMALL, atol=1e-5)
    assert result.max_overspeed_mps == pytest.approx(1.0, abs=1e-4)  # 12 m/s on an 11 m/s lane
    assert {(a, b) for _, a, b in result.overlaps} == {("touching", "touched")}
    assert len(result.overlaps) == T_SMALL


def test_split_polyline_equal_pieces_that_join():
    line = np.stack([np.linspace(0.0, 120.0, 241), np.zeros(241)], -1)
    pieces = split_polyline(line, 50.0)
    assert len(pieces) == 3
    for piece, start in zip(pieces, (0.0, 40.0, 80.0)):
        np.testing.assert_allclose(piece[[0, -1], 0], [start, start + 40.0], atol=1e-9)
    assert len(split_polyline(line[:81], 50.0)) == 1  # 40 m: one piece, unchanged
    np.testing.assert_allclose(split_polyline(line[:81], 50.0)[0], line[:81])


def test_kinematic_heading_rear_axle_moves_along_heading():
    radius, rear_axle = 12.0, 1.461
    angle = np.linspace(0.0, np.pi, 400)
    centre = radius * np.stack([np.cos(angle), np.sin(angle)], -1)
    headings = kinematic_heading(centre, np.pi / 2, rear_axle)
    rear = centre - rear_axle * np.stack([np.cos(headings), np.sin(headings)], -1)
    motion = np.arctan2(np.diff(rear[:, 1]), np.diff(rear[:, 0]))
    error = (motion - headings[1:] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(error[50:]).max() < 0.01
    # steady state on a circle: the rear axle runs on the circle of radius sqrt(R^2 - b^2),
    # so the heading lags the centre's tangent by asin(b / R)
    tangent = angle[-1] + np.pi / 2
    lag = (tangent - headings[-1] + np.pi) % (2 * np.pi) - np.pi
    assert lag == pytest.approx(np.arcsin(rear_axle / radius), abs=0.01)
    straight = kinematic_heading(np.stack([np.arange(10.0), np.arange(10.0)], -1), 0.0, 1.461)
    error = np.abs(straight - np.pi / 4)  # aligns with a straight path it starts across
    assert np.all(np.diff(error[1:]) < 0) and error[-1] < 0.005


def test_driver_populations_are_careful():
    from dtpp_jax.data.sumo.demand import MAX_SPEED_FACTOR, MIN_TIME_GAP_S, vehicle_types

    for seed in range(20):
        for vtype in vehicle_types(np.random.default_rng(seed), allow_bicycles=True):
            upper = float(vtype["speedFactor"].rstrip(")").split(",")[-1])
            assert upper <= MAX_SPEED_FACTOR <= 1.0, vtype
            assert vtype["tau"] >= MIN_TIME_GAP_S >= 1.0 and vtype["minGap"] >= 2.0, vtype
            assert vtype["carFollowModel"] == "IDM" and vtype["decel"] <= 3.0, vtype


# ------------------------------------------------------------------ generated scenarios

pytest.importorskip("sumo", reason="optional SUMO extra not installed (pip install -e .[sumo])")
pytest.importorskip("libsumo", reason="optional SUMO extra not installed (pip install -e .[sumo])")

from dtpp_jax.data import safe_pickle  # noqa: E402
from dtpp_jax.data.sumo import KINDS, generate_scenarios  # noqa: E402


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """One 12 s scenario of every network kind, with the quality of its recorded drivers."""
    files = generate_scenarios(tmp_path_factory.mktemp("drivers"), num_scenarios=len(KINDS),
                               seed=31, duration_s=12.0, warmup_s=40.0, workers=2,
                               progress=False)
    scenarios = [safe_pickle.load(f) for f in files]
    return [(sd, quality.driving_quality(sd)) for sd in scenarios]


@pytest.mark.sumo
@pytest.mark.slow
def test_recorded_drivers_never_speed(generated):
    for sd, result in generated:
        # lateral (sub-lane) speed adds a little to |velocity| during lane changes
        assert result.max_overspeed_mps < 0.25, (sd["id"], result.max_overspeed_mps)


@pytest.mark.sumo
@pytest.mark.slow
def test_recorded_drivers_keep_time_gaps(generated):
    gaps = np.concatenate([result.time_gaps_s for _, result in generated])
    assert gaps.size > 200
    assert np.percentile(gaps, 2) >= 1.0, np.percentile(gaps, [0, 1, 2, 5])
    assert gaps.min() >= 0.5, gaps.min()


@pytest.mark.sumo
@pytest.mark.slow
def test_no_collisions_or_teleports(generated):
    for sd, result in generated:
        assert sd["metadata"]["num_collisions"] == 0 and sd["metadata"]["num_teleports"] == 0
        assert not result.overlaps, (sd["id"], result.overlaps[:5])
        vehicles = [t for t in sd["tracks"].values() if t["type"] == "VEHICLE"]
        for track in vehicles:  # no jumps: a teleport would show as one
            state = track["state"]
            both = state["valid"][1:] & state["valid"][:-1]
            step = np.linalg.norm(np.diff(state["position"][:, :2], axis=0), axis=-1)[both]
            assert (step < 4.5).all(), sd["id"]  # < 45 m/s


@pytest.mark.sumo
@pytest.mark.slow
def test_exported_lanes_are_short_connected_pieces(generated):
    for sd, _ in generated:
        lanes = {int(k): f for k, f in sd["map_features"].items()
                 if f["type"].startswith("LANE_")}
        by_sumo_lane: dict = {}
        for lane_id, lane in lanes.items():
            length = np.linalg.norm(np.diff(lane["polyline"][:, :2], axis=0), axis=-1).sum()
            assert length <= MAX_LANE_PIECE_M + 1e-3, (sd["id"], lane_id, length)
            by_sumo_lane.setdefault(lane["sumo_id"], []).append((lane["sumo_piece"], lane_id))
        split = 0
        for pieces in by_sumo_lane.values():
            ids = [lane_id for _, lane_id in sorted(pieces)]
            split += len(ids) > 1
            for before, after in zip(ids[:-1], ids[1:]):
                assert lanes[before]["exit_lanes"] == [after], (sd["id"], before)
                assert lanes[after]["entry_lanes"] == [before], (sd["id"], after)
                np.testing.assert_allclose(lanes[before]["polyline"][-1],
                                           lanes[after]["polyline"][0], atol=1e-4)
        assert split > 0, sd["id"]  # every network has roads longer than one piece
        # a junction lane may not be slower than both roads it joins (nuPlan's connectors)
        for lane in lanes.values():
            if lane["interpolating"] and lane["type"] == "LANE_SURFACE_STREET":
                joined = [lanes[j]["speed_limit_kmh"] for j in
                          lane["entry_lanes"] + lane["exit_lanes"]]
                assert lane["speed_limit_kmh"] >= min(joined) - 1e-6, sd["id"]

"""Closed-loop ego-tests (host side, numpy): which recorded vehicle drives, from when, how long,
and what kind of driving its test is.

An ego-test is one recorded vehicle of one scenario simulated as the ego (Waymax / GPUDrive
let any object be controlled): the rest of the scene stays as recorded, the recorded SDC (if
any) becoming an ordinary object, log-replayed or IDM. Its route is its own recorded future.

Eligibility of a vehicle (`select_egos`), in log steps of 0.1 s:
- a VEHICLE track observed at every step of a run of at least H + min_steps steps (H = 21,
  the 2 s history ending at t0, then min_steps simulated steps: 6 s by default);
- t0 = the first step of the first such run + H - 1; steps = the rest of the run after t0,
  at most max_steps (15 s), rounded down to one of STEP_BUCKETS so that few simulation
  lengths compile;
- it moves: its centre gets at least min_motion_m away from where it is at t0.
`--ego sdc` keeps only the recorded SDC (the same rules); `--ego vehicles` keeps every
eligible vehicle, the SDC first, then in the order of a stable hash of (scenario id, track
id), at most max_per_scene per scenario. The selection depends only on the file's content.

Scenario types (`scenario_tags`, from the map and log of the built SimScenario over the
test's window): see TYPES; `primary_type` picks the first tag in TYPES order, so each test is
counted in one type.
"""
from __future__ import annotations

import dataclasses
import hashlib

import numpy as np

STEP_BUCKETS = (150, 100, 70, 60)  # simulated steps a test is rounded down to
MIN_STEPS = 60  # 6 s of closed loop at least
MIN_MOTION_M = 5.0
VEHICLE_KIND = 0  # dtpp_jax.data.scenarionet AGENT_TYPES index of VEHICLE

TYPES = ("near_static_start", "stop_at_red_light", "pedestrian_crossing", "roundabout",
         "left_turn", "right_turn", "merge", "lane_change", "following", "free_driving")
NEAR_STATIC_SPEED = 1.0  # m/s at t0
STOPPED_SPEED = 0.5  # m/s, "stops" in the window
TURN_RAD = np.pi / 4  # net heading change of a turn
RED_LIGHT_RADIUS_M = 30.0  # a red light on a route lane this close to where the ego stops
VULNERABLE_RADIUS_M = 3.0  # a pedestrian / cyclist this close to the ego's way ahead
CROSSING_LOOKAHEAD_STEPS = 30
FOLLOW_AHEAD_M = 40.0
FOLLOW_LATERAL_M = 2.0
FOLLOW_FRACTION = 0.5  # of the window's steps with a leader
LANE_MATCH_M = 2.5  # the ego is "in" a lane within this of its centreline, heading aligned
LANE_MATCH_RAD = np.pi / 6
NEIGHBOUR_GAP_M = (2.0, 5.0)  # centreline spacing of side-by-side lanes
LANE_SAMPLE_STEPS = 5  # the lane under the ego is looked up every 0.5 s


@dataclasses.dataclass(frozen=True)
class EgoTest:
    """One closed-loop test: `ego_id` of `file` simulated for `steps` steps from log step t0."""

    file: str
    scenario_id: str
    ego_id: str
    is_sdc: bool
    t0: int
    steps: int

    @property
    def test_id(self) -> str:
        """'<scenario id>/<ego track id>', unique within a benchmark."""
        return f"{self.scenario_id}/{self.ego_id}"

    def as_dict(self) -> dict:
        return {**dataclasses.asdict(self), "test_id": self.test_id}


def bucket_steps(available: int, max_steps: int = STEP_BUCKETS[0]) -> int:
    """max_steps when the log has that many steps, else the largest of STEP_BUCKETS that fits
    in `available` (0 when none does)."""
    if available >= max_steps:
        return max_steps
    fitting = [b for b in STEP_BUCKETS if b <= available]
    return max(fitting) if fitting else 0


def ego_window(valid: np.ndarray, *, history_steps: int, min_steps: int = MIN_STEPS,
               max_steps: int = STEP_BUCKETS[0]) -> tuple[int, int] | None:
    """(t0, steps) of a track with observation mask `valid` (T,) bool, or None.

    t0 closes the first observed run of >= history_steps + min_steps steps with its full
    history; steps = bucket_steps of the run's remaining length after t0.
    """
    need = history_steps + min_steps
    run_start, run = 0, 0
    for t, seen in enumerate(np.append(np.asarray(valid, bool), False)):
        if seen:
            if run == 0:
                run_start = t
            run += 1
            continue
        if run >= need:
            t0 = run_start + history_steps - 1
            steps = bucket_steps(run_start + run - 1 - t0, max_steps)
            if steps >= min_steps:
                return t0, steps
        run = 0
    return None


def _order_key(scenario_id: str, track_id: str) -> str:
    return hashlib.sha256(f"{scenario_id}/{track_id}".encode()).hexdigest()


def select_egos(prep, *, file: str, mode: str = "vehicles", max_per_scene: int = 8,
                history_steps: int = 21, min_steps: int = MIN_STEPS,
                max_steps: int = STEP_BUCKETS[0], min_motion_m: float = MIN_MOTION_M
                ) -> tuple[list[EgoTest], str]:
    """The ego-tests of one prepared scenario (module docstring for the rules).

    prep: dtpp_jax.data.scenarionet.PreparedScenario. mode: "sdc" or "vehicles".
    max_per_scene: cap on tests per scenario (0 = no cap).
    Returns (tests, reason): reason says why the list is empty ("" otherwise).
    Raises ValueError for an unknown mode.
    """
    if mode not in ("sdc", "vehicles"):
        raise ValueError(f"ego mode {mode!r}: expected 'sdc' or 'vehicles'")
    tracks = prep.tracks
    if mode == "sdc":
        if prep.sdc_id is None or prep.sdc_id not in tracks.ids:
            return [], "no recorded ego (metadata sdc_id); use --ego vehicles"
        candidates = [tracks.ids.index(prep.sdc_id)]
    else:
        candidates = [k for k in np.flatnonzero(tracks.kinds == VEHICLE_KIND)]
    tests = []
    for k in candidates:
        window = ego_window(tracks.valid[k], history_steps=history_steps, min_steps=min_steps,
                            max_steps=max_steps)
        if window is None:
            continue
        t0, steps = window
        travel = np.linalg.norm(tracks.xy[k, t0:t0 + steps + 1] - tracks.xy[k, t0], axis=-1)
        if travel.max() < min_motion_m:
            continue
        track_id = tracks.ids[k]
        tests.append(EgoTest(file=file, scenario_id=prep.scenario_id, ego_id=track_id,
                             is_sdc=track_id == prep.sdc_id, t0=int(t0), steps=int(steps)))
    tests.sort(key=lambda e: (not e.is_sdc, _order_key(e.scenario_id, e.ego_id)))
    if max_per_scene:
        tests = tests[:max_per_scene]
    if tests:
        return tests, ""
    who = "the SDC" if mode == "sdc" else "no vehicle"
    return [], (f"{who} is observed for {history_steps} + {min_steps} steps and moves "
                f">= {min_motion_m} m" if mode == "vehicles" else
                f"{who} is not observed for {history_steps} + {min_steps} steps or does not "
                f"move {min_motion_m} m")


# ------------------------------------------------------------------------------ tagging


def _window(world, steps: int) -> np.ndarray:
    start = int(world.t0_index)
    rows = np.arange(start, start + steps + 1)
    return rows[np.asarray(world.ego_valid)[rows]]


def _net_heading_change(heading: np.ndarray) -> float:
    return float(np.unwrap(heading)[-1] - np.unwrap(heading)[0]) if len(heading) else 0.0


def _lane_under(world, xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """(n,) world lane row the ego is in at each of n poses (-1 outside every lane)."""
    lanes = np.asarray(world.lanes, np.float64)  # (L, Q, 3)
    valid = np.asarray(world.lanes_valid)
    gap = np.linalg.norm(lanes[None, :, :, :2] - xy[:, None, None], axis=-1)  # (n, L, Q)
    turn = np.abs((lanes[None, :, :, 2] - heading[:, None, None] + np.pi) % (2 * np.pi) - np.pi)
    gap = np.where(valid[None] & (turn < LANE_MATCH_RAD), gap, np.inf).min(axis=-1)  # (n, L)
    best = gap.argmin(axis=-1)
    return np.where(gap[np.arange(len(xy)), best] < LANE_MATCH_M, best, -1)


def _reachable(world, start: int, hops: int) -> set[int]:
    succ = np.asarray(world.lane_successors)
    seen, frontier = {start}, {start}
    for _ in range(hops):
        frontier = {int(s) for f in frontier for s in succ[f] if s >= 0} - seen
        seen |= frontier
    return seen


def _side_by_side(world, a: int, b: int, point: np.ndarray) -> bool:
    """Lanes a and b run parallel (heading within LANE_MATCH_RAD) with centrelines
    NEIGHBOUR_GAP_M apart next to `point` (2,)."""
    lanes, valid = np.asarray(world.lanes, np.float64), np.asarray(world.lanes_valid)
    near = []
    for k in (a, b):
        pts = lanes[k][valid[k]]
        near.append(pts[np.linalg.norm(pts[:, :2] - point, axis=-1).argmin()])
    turn = abs((near[0][2] - near[1][2] + np.pi) % (2 * np.pi) - np.pi)
    normal = np.array([-np.sin(near[0][2]), np.cos(near[0][2])])
    gap = abs(float((near[1][:2] - near[0][:2]) @ normal))
    return bool(turn < LANE_MATCH_RAD and NEIGHBOUR_GAP_M[0] <= gap <= NEIGHBOUR_GAP_M[1])


def _lane_change(world, lanes_seq: np.ndarray, xy: np.ndarray) -> bool:
    """The lane under the ego switches to a parallel neighbour (not a successor chain)."""
    for i in range(1, len(lanes_seq)):
        a, b = int(lanes_seq[i - 1]), int(lanes_seq[i])
        if a < 0 or b < 0 or a == b:
            continue
        if b in _reachable(world, a, 3) or a in _reachable(world, b, 3):
            continue
        if _side_by_side(world, a, b, xy[i]):
            return True
    return False


def _merge(world, lanes_seq: np.ndarray, rows: np.ndarray) -> bool:
    """The ego drives onto an unsignalised lane that two parallel lanes (side by side where
    they start, e.g. an on-ramp beside the main road) flow into."""
    succ = np.asarray(world.lane_successors)
    lanes, valid = np.asarray(world.lanes, np.float64), np.asarray(world.lanes_valid)
    lit = np.asarray(world.lane_lights)[:, rows, :3].any(axis=(1, 2))
    for lane in set(lanes_seq[lanes_seq >= 0].tolist()):
        feeders = [k for k in range(len(succ)) if lane in succ[k] and valid[k].any()]
        if lit[lane] or len(feeders) < 2:
            continue
        for i, p in enumerate(feeders):
            for q in feeders[i + 1:]:
                if _side_by_side(world, p, q, lanes[p][0, :2]):
                    return True
    return False


def _red_light_stop(world, rows: np.ndarray, xy: np.ndarray, speed: np.ndarray) -> bool:
    moving_before = np.maximum.accumulate(speed) > 2.0
    stopped = np.flatnonzero((speed < STOPPED_SPEED) & moving_before)
    if not len(stopped):
        return False
    red = np.asarray(world.lane_lights)[:, rows, 2].any(axis=1) & np.asarray(world.lane_on_route)
    if not red.any():
        return False
    points = np.asarray(world.lanes)[red][..., :2][np.asarray(world.lanes_valid)[red]]
    return bool(np.linalg.norm(points - xy[stopped[0]], axis=-1).min() < RED_LIGHT_RADIUS_M)


def _vulnerable_near(world, rows: np.ndarray, xy: np.ndarray) -> bool:
    """A pedestrian or cyclist comes within VULNERABLE_RADIUS_M of where the ego will be in
    the next CROSSING_LOOKAHEAD_STEPS steps (it is on or beside the ego's way)."""
    types = np.asarray(world.object_types)
    people = np.flatnonzero(types[:, 1] + types[:, 2] > 0)
    if not len(people):
        return False
    where = np.asarray(world.objects)[people][:, rows, :2]  # (n, W, 2)
    seen = np.asarray(world.objects_valid)[people][:, rows]
    steps = len(rows)
    ahead = np.arange(steps)[:, None] + np.arange(CROSSING_LOOKAHEAD_STEPS + 1)[None]
    path = xy[np.minimum(ahead, steps - 1)]  # (W, F, 2) the ego's next poses from each step
    gap = np.linalg.norm(where[:, :, None] - path[None], axis=-1).min(axis=-1)  # (n, W)
    return bool(np.any(seen & (gap < VULNERABLE_RADIUS_M)))


def _has_leader(world, rows: np.ndarray, xy: np.ndarray, heading: np.ndarray) -> bool:
    cars = np.flatnonzero(np.asarray(world.object_types)[:, 0] > 0)
    if not len(cars):
        return False
    rel = np.asarray(world.objects)[cars][:, rows, :2] - xy[None]  # (n, W, 2)
    ahead = rel[..., 0] * np.cos(heading) + rel[..., 1] * np.sin(heading)
    side = -rel[..., 0] * np.sin(heading) + rel[..., 1] * np.cos(heading)
    seen = np.asarray(world.objects_valid)[cars][:, rows]
    led = (seen & (ahead > 0) & (ahead < FOLLOW_AHEAD_M) & (np.abs(side) < FOLLOW_LATERAL_M))
    return bool(led.any(axis=0).mean() >= FOLLOW_FRACTION)


def scenario_tags(world, steps: int, *, scenario_id: str = "") -> tuple[str, ...]:
    """Every TYPES tag that applies to the test of `world` (a numpy SimScenario) over its
    logged ego window of `steps` steps from t0, in TYPES order ("free_driving" when none)."""
    rows = _window(world, steps)
    log = np.asarray(world.ego_log, np.float64)[rows]
    xy, heading, speed = log[:, :2], log[:, 2], np.hypot(log[:, 3], log[:, 4])
    turn = _net_heading_change(heading)
    lanes_seq = _lane_under(world, xy[::LANE_SAMPLE_STEPS], heading[::LANE_SAMPLE_STEPS])
    checks = {
        "near_static_start": bool(speed[0] < NEAR_STATIC_SPEED),
        "stop_at_red_light": _red_light_stop(world, rows, xy, speed),
        "pedestrian_crossing": _vulnerable_near(world, rows, xy),
        "roundabout": "roundabout" in scenario_id,
        "left_turn": turn > TURN_RAD,
        "right_turn": turn < -TURN_RAD,
        "merge": _merge(world, lanes_seq, rows),
        "lane_change": _lane_change(world, lanes_seq, xy[::LANE_SAMPLE_STEPS]),
        "following": _has_leader(world, rows, xy, heading),
    }
    tags = tuple(t for t in TYPES if checks.get(t))
    return tags or ("free_driving",)


def primary_type(tags: tuple[str, ...]) -> str:
    """The first of `tags` in TYPES order (one type per test for per-type reports)."""
    for t in TYPES:
        if t in tags:
            return t
    raise ValueError(f"no known scenario type in {tags}; expected some of {TYPES}")

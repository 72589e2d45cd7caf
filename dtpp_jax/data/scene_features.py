"""The parts of one Sample cut from prepared arrays, in the ego frame at t0 (host side,
numpy): ego and agent histories and futures, lanes, crosswalks, route lanes, reference
paths and their obstacles (the rules: dtpp_jax.data.scenarionet's module docstring).

Metres, radians, m/s; ego frame: rear axle origin, x forward.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from dtpp_jax.config import PlannerConfig, SceneConfig
from dtpp_jax.data import paths
from dtpp_jax.data.scenario_arrays import STATIC_KIND, Lanes, Tracks, dedupe
from dtpp_jax.geometry import vectors_to_frame, wrap_angle
from dtpp_jax.scene import Scene

MAP_RADIUS_M = 80.0
# Lanes handed to the path builder: a path reaches 120 m of arc length (so its lanes come
# within 120 m of the ego) from a start lane within a few metres.
PATH_LANE_RADIUS_M = 130.0
ROUTE_MATCH_DISTANCE_M = 2.0  # ego centre to lane centre line
ROUTE_MATCH_HEADING_RAD = np.pi / 4
STATIC_SPEED_MPS = 0.5  # agents slower than this are obstacles for the path cost


# ----------------------------------------------------------------------------- ego frame


@dataclasses.dataclass(frozen=True)
class EgoFrame:
    """The ego frame at t0: world point p -> R(-yaw) (p - origin)."""

    origin: np.ndarray  # (2,) world, rear axle
    yaw: float

    def points(self, xy: np.ndarray) -> np.ndarray:
        return vectors_to_frame(np.asarray(xy) - self.origin, self.yaw)

    def vectors(self, v: np.ndarray) -> np.ndarray:
        return vectors_to_frame(np.asarray(v), self.yaw)

    def headings(self, heading: np.ndarray) -> np.ndarray:
        return wrap_angle(np.asarray(heading) - self.yaw)


# --------------------------------------------------------------------------- agents


def rear_axle(xy: np.ndarray, heading: np.ndarray, offset: float) -> np.ndarray:
    return xy - offset * np.stack([np.cos(heading), np.sin(heading)], -1)


def _fill_index(steps: np.ndarray, valid_row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For steps (K,) (possibly outside the log): observed mask (K,), and the index of the
    nearest observed step at or after each (requires the last step observed)."""
    inside = (steps >= 0) & (steps < valid_row.shape[0])
    observed = inside & valid_row[np.clip(steps, 0, valid_row.shape[0] - 1)]
    position = np.where(observed, np.arange(len(steps)), len(steps) - 1)
    later = np.minimum.accumulate(position[::-1])[::-1]
    return observed, steps[later]


def ego_history(tracks: Tracks, ego: int, rear: np.ndarray, hist: np.ndarray,
                frame: EgoFrame) -> np.ndarray:
    """(H, 7): x, y, heading in the ego frame; vx, vy, ax, ay in the body frame of each step."""
    _, idx = _fill_index(hist, tracks.valid[ego])
    heading = tracks.heading[ego, idx]
    body_v = vectors_to_frame(tracks.velocity[ego, idx], heading)
    body_a = vectors_to_frame(tracks.accel[ego, idx], heading)
    return np.concatenate([frame.points(rear[idx]), frame.headings(heading)[:, None],
                           body_v, body_a], axis=1).astype(np.float32)


def nearest_agents(tracks: Tracks, ego: int, t0: int, frame: EgoFrame, count: int
                   ) -> np.ndarray:
    candidates = np.flatnonzero(tracks.valid[:, t0] & (tracks.kinds >= 0))
    candidates = candidates[candidates != ego]
    distance = np.linalg.norm(frame.points(tracks.xy[candidates, t0]), axis=-1)
    return candidates[np.argsort(distance, kind="stable")[:count]]


def agent_history(tracks: Tracks, agents: np.ndarray, hist: np.ndarray, frame: EgoFrame,
                  cfg: SceneConfig) -> tuple[np.ndarray, np.ndarray]:
    """(A, H, 11) AGENT_PAST_COLUMNS and (A, H) observed mask; padding rows are zero."""
    past = np.zeros((cfg.num_agents, cfg.history_steps, 11), np.float32)
    valid = np.zeros((cfg.num_agents, cfg.history_steps), bool)
    for row, k in enumerate(agents):
        observed, idx = _fill_index(hist, tracks.valid[k])
        one_hot = np.zeros((len(idx), 3))
        one_hot[:, tracks.kinds[k]] = 1.0
        past[row] = np.concatenate([
            frame.points(tracks.xy[k, idx]), frame.headings(tracks.heading[k, idx])[:, None],
            frame.vectors(tracks.velocity[k, idx]), tracks.yaw_rate[k, idx][:, None],
            tracks.size[k, idx], one_hot], axis=1)
        valid[row] = observed
    return past, valid


def future_poses(xy: np.ndarray, heading: np.ndarray, valid: np.ndarray, rows: np.ndarray,
                 fut: np.ndarray, frame: EgoFrame) -> tuple[np.ndarray, np.ndarray]:
    """(n, F, 3) x, y, heading in the ego frame and (n, F) mask (zeros beyond the log)."""
    inside = fut < xy.shape[1]
    idx = np.where(inside, fut, 0)
    mask = valid[rows][:, idx] & inside[None]
    poses = np.concatenate([frame.points(xy[rows][:, idx]),
                            frame.headings(heading[rows][:, idx])[..., None]], axis=-1)
    return np.where(mask[..., None], poses, 0.0).astype(np.float32), mask


def pad_rows(x: np.ndarray, count: int) -> np.ndarray:
    out = np.zeros((count,) + x.shape[1:], x.dtype)
    out[: len(x)] = x
    return out


# --------------------------------------------------------------------------------- map


@dataclasses.dataclass(frozen=True)
class LocalLanes:
    """The lanes of one sample in its ego frame (computed once per sample)."""

    lanes: Lanes
    points: np.ndarray  # (sum N_i, 2) ego frame
    distance: np.ndarray  # (sum N_i,) m from the ego
    nearest: np.ndarray  # (L,) m, each lane's nearest point

    @classmethod
    def of(cls, lanes: Lanes, frame: EgoFrame) -> "LocalLanes":
        points = frame.points(lanes.points)
        distance = np.sqrt(np.sum(points ** 2, axis=1))
        nearest = (np.minimum.reduceat(distance, lanes.starts) if len(lanes.ids)
                   else np.zeros((0,)))
        return cls(lanes=lanes, points=points, distance=distance, nearest=nearest)

    def line(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Lane k's points (N_k, 2) and their distances (N_k,)."""
        part = slice(self.lanes.starts[k], self.lanes.starts[k] + len(self.lanes.polylines[k]))
        return self.points[part], self.distance[part]


def lane_features(local: LocalLanes, t0: int, count: int, num_points: int,
                  subset: list[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(count, Q, 7) LANE_COLUMNS and (count, Q) mask: the nearest lanes (of `subset`, default
    all) within MAP_RADIUS_M, each cut to its run of points inside the radius that holds its
    nearest point and resampled by arc length."""
    out = np.zeros((count, num_points, 7), np.float32)
    valid = np.zeros((count, num_points), bool)
    near = local.nearest <= MAP_RADIUS_M
    if subset is not None:
        chosen = np.zeros_like(near)
        chosen[subset] = True
        near &= chosen
    candidates = np.flatnonzero(near)
    row = 0
    for k in candidates[np.argsort(local.nearest[candidates], kind="stable")]:
        if row == count:
            break
        points, distance = local.line(k)
        run = _run_inside(distance)
        if run.stop - run.start < 2:
            continue  # one point inside the radius: no direction
        xy, heading = resample(points[run], num_points)
        out[row, :, :2], out[row, :, 2] = xy, heading
        out[row, :, 3 + local.lanes.light_at[k, t0]] = 1.0
        valid[row] = True
        row += 1
    return out, valid


def _run_inside(distance: np.ndarray) -> slice:
    """The run of consecutive points (of one lane's distances (N,)) within MAP_RADIUS_M that
    holds the lane's nearest point."""
    inside = distance <= MAP_RADIUS_M
    centre = int(np.argmin(distance))
    if not inside[centre]:
        return slice(0, 0)
    return _expand(inside, centre)


def _expand(inside: np.ndarray, centre: int) -> slice:
    """The run of True in `inside` (N,) around index `centre`."""
    outside = np.flatnonzero(~inside)
    before, after = outside[outside < centre], outside[outside > centre]
    return slice(int(before[-1]) + 1 if len(before) else 0,
                 int(after[0]) if len(after) else len(inside))


def resample(xy: np.ndarray, num_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Points (N >= 2, 2) -> (Q, 2) evenly spaced by arc length, ends kept, and the heading
    (Q,) of the segment under each sample."""
    seg = np.diff(xy, axis=0)
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
    targets = np.linspace(0.0, along[-1], num_points)
    points = np.stack([np.interp(targets, along, xy[:, 0]),
                       np.interp(targets, along, xy[:, 1])], axis=-1)
    under = np.clip(np.searchsorted(along, targets, side="right") - 1, 0, len(seg) - 1)
    return points, wrap_angle(np.arctan2(seg[under, 1], seg[under, 0]))


def crosswalk_features(polygons: list[np.ndarray], frame: EgoFrame, cfg: SceneConfig
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(C, Q, 3) x, y, heading of the nearest crosswalk outlines within MAP_RADIUS_M."""
    out = np.zeros((cfg.num_crosswalks, cfg.crosswalk_points, 3), np.float32)
    valid = np.zeros((cfg.num_crosswalks, cfg.crosswalk_points), bool)
    outlines = []
    for polygon in polygons:
        ring = dedupe(np.concatenate([polygon, polygon[:1]]))
        if len(ring) < 2:
            continue
        xy, heading = resample(frame.points(ring), cfg.crosswalk_points)
        distance = float(np.min(np.linalg.norm(xy, axis=1)))
        if distance <= MAP_RADIUS_M:
            outlines.append((distance, xy, heading))
    outlines.sort(key=lambda item: item[0])
    for row, (_, xy, heading) in enumerate(outlines[: cfg.num_crosswalks]):
        out[row, :, :2], out[row, :, 2] = xy, heading
        valid[row] = True
    return out, valid


def route_lanes(lanes: Lanes, tracks: Tracks, ego: int, t0: int, fut: np.ndarray
                ) -> list[int]:
    """Lanes the ego drives along from t0 to the end of its recorded future, in order, then
    their recorded neighbours. Each observed step is matched to the nearest lane point within
    ROUTE_MATCH_DISTANCE_M whose heading is within ROUTE_MATCH_HEADING_RAD of the ego's."""
    steps = np.concatenate([[t0], fut[fut < tracks.valid.shape[1]]])
    steps = steps[tracks.valid[ego, steps]]
    if len(lanes.ids) == 0 or len(steps) == 0:
        return []
    xy, heading = tracks.xy[ego, steps], tracks.heading[ego, steps]
    low, high = xy.min(axis=0) - ROUTE_MATCH_DISTANCE_M, xy.max(axis=0) + ROUTE_MATCH_DISTANCE_M
    near = np.flatnonzero(np.all((lanes.points >= low) & (lanes.points <= high), axis=1))
    if len(near) == 0:
        return []
    gap = np.linalg.norm(xy[:, None, :] - lanes.points[near][None], axis=-1)  # (K, M)
    turn = np.abs(wrap_angle(lanes.point_heading[near][None] - heading[:, None]))
    gap = np.where((gap <= ROUTE_MATCH_DISTANCE_M) & (turn <= ROUTE_MATCH_HEADING_RAD), gap,
                   np.inf)
    best = np.argmin(gap, axis=1)
    matched = np.isfinite(gap[np.arange(len(steps)), best])
    visited = list(dict.fromkeys(int(lanes.owner[near[b]]) for b in best[matched]))
    extra = [n for lane in visited for n in lanes.neighbours[lane]]
    return list(dict.fromkeys(visited + extra))


def with_paths(scene: Scene, local: LocalLanes, tracks: Tracks, ego: int, t0: int,
               route: list[int], frame: EgoFrame, scene_cfg: SceneConfig,
               planner_cfg: PlannerConfig) -> Scene:
    """Scene with reference paths from the lanes within PATH_LANE_RADIUS_M (ego frame)."""
    keep = np.flatnonzero(local.nearest <= PATH_LANE_RADIUS_M)
    index = {int(k): i for i, k in enumerate(keep)}
    polylines = [local.line(k)[0] for k in keep]
    successors = [[index[j] for j in local.lanes.successors[k] if j in index] for k in keep]
    route_local = [index[k] for k in route if k in index] or None
    ref = paths.build_paths_from_polylines(
        polylines, successors, route_local, np.zeros(3), obstacles(tracks, ego, t0, frame),
        scene_cfg=scene_cfg, planner_cfg=planner_cfg, route_lanes=route_local)
    return scene.replace(paths=ref.paths, paths_valid=ref.valid)


def obstacles(tracks: Tracks, ego: int, t0: int, frame: EgoFrame) -> np.ndarray:
    """(n, 2) ego-frame centres at t0 of stationary vehicles and of cones / barriers."""
    speed = np.linalg.norm(tracks.velocity[:, t0], axis=-1)
    still = ((tracks.kinds == 0) & (speed < STATIC_SPEED_MPS)) | (tracks.kinds == STATIC_KIND)
    still &= tracks.valid[:, t0]
    still[ego] = False
    return frame.points(tracks.xy[still, t0]).reshape(-1, 2)



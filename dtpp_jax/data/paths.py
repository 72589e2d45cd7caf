"""Reference paths (host side, numpy): lane polylines -> P fixed-shape paths for the planner.

Method (REFERENCE.md section 3.1), in whatever planar frame the inputs share (the ego frame
for nuPlan feature files, the world frame in the closed-loop simulator):
1. Lanes are cleaned (repeated points dropped), resampled at the path spacing (0.1 m) and
   smoothed (`smoothed_lane`: two moving-average passes over at least SMOOTHING_WINDOW_M;
   the feature files' lane points jitter by about 0.1 m, which raw differences would turn
   into heading noise). Everything is computed around the ego (large world coordinates are
   fine) and shifted back at the end.
2. Start lanes: the allowed lanes (`start_candidates`, default all) that pass within
   `START_MAX_DISTANCE_M` of the ego, run within `START_MAX_HEADING_DIFF` of its heading and do
   not end behind it. Successor links are given or rebuilt by `geometric_successors`.
3. Depth-first search along successors collects lane chains reaching `MAX_PATH_LENGTH_M` past
   the ego (or ending at a dead end). At a fork, successors on the route are preferred.
4. For every chain and every join target d in `JOIN_TARGETS_M` (5/10/15/20 m along the lane
   from the ego's projection), a cubic Bezier leaves the ego pose along its heading and meets
   the lane tangentially at d; the lane follows. Each candidate gets the path cost
       cost = 10 * obstacle_on_path + 1 * lateral_offset + 0.1 * curvature
   obstacle_on_path: 1 when an obstacle lies within `OBSTACLE_CLEARANCE_M` of a path sample;
   lateral_offset: mean distance (m) of the path's samples in the first `COST_WINDOW_M` to the
     lane centre line (the ego's offset plus how long the join takes to reach the lane);
   curvature: sum of |curvature| (1/m) over the 0.1 m samples of the first `COST_WINDOW_M`
     (ten times the total turning in rad), which penalises abrupt joins.
   The cheapest join is kept per chain (a chain that ends within 5 m of the ego gives none).
   With `route_first` (the closed-loop world), a chain also pays
       OFF_ROUTE_WEIGHT * (metres of the chain past its first non-route lane) / MAX_PATH_LENGTH_M
   so that the path that follows the route's lanes ranks first: at an intersection every
   connector the ego's box touched is a route lane, and the sharper turn the expert took
   otherwise loses to a straighter connector on curvature alone.
5. Paths of at least `MIN_PATH_LENGTH_M` are kept when any exists; geometric duplicates are
   dropped; the P = scene_cfg.num_paths cheapest remain, resampled at planner_cfg.path_spacing
   into (P, S, 4) [x, y, yaw, curvature] with a prefix validity mask. Missing rows are padding
   (invalid, cost inf). Without any usable lane, one straight path of `MAX_PATH_LENGTH_M`
   along the ego heading is returned (its cost has no lateral term).
Units: metres, radians, curvature in 1/m (positive = turning left).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
from flax import struct

from dtpp_jax.config import PlannerConfig, SceneConfig
from dtpp_jax.geometry import wrap_angle

MAX_PATH_LENGTH_M = 120.0
MIN_PATH_LENGTH_M = 60.0
JOIN_TARGETS_M = (5.0, 10.0, 15.0, 20.0)
OBSTACLE_WEIGHT = 10.0
OFF_ROUTE_WEIGHT = 10.0  # a chain wholly off the route costs as much as a blocked one
LATERAL_WEIGHT = 1.0
CURVATURE_WEIGHT = 0.1
OBSTACLE_CLEARANCE_M = 1.5
COST_WINDOW_M = 20.0
START_MAX_DISTANCE_M = 4.0
START_MAX_HEADING_DIFF = np.pi / 3
SMOOTHING_WINDOW_M = 3.0
SMOOTHING_VERTEX_SPANS = 3.0
CURVATURE_SMOOTHING_SAMPLES = 5
DUPLICATE_DISTANCE_M = 0.3
MAX_CHAINS = 64
MIN_LANE_LENGTH_M = 0.5
SUCCESSOR_MAX_GAP_M = 1.0
SUCCESSOR_MAX_HEADING_DIFF = np.pi / 4
HEADING_SPAN_M = 2.0  # lane end headings are measured over this much arc length


@struct.dataclass
class ReferencePaths:
    """P reference paths of one scene (numpy, host side).

    Fields:
      paths: (P, S, 4) f32 [x, y, yaw, curvature] every path_spacing metres of arc length;
        m, rad (wrapped to (-pi, pi]), 1/m. Invalid samples are zero.
      valid: (P, S) bool, a prefix of each row; a row is padding iff valid[p, 0] is False.
      cost: (P,) f32 path cost (module docstring), ascending over valid rows; inf for padding.
      length_m: (P,) f32 arc length of each valid path (m); 0 for padding.
    """

    paths: np.ndarray
    valid: np.ndarray
    cost: np.ndarray
    length_m: np.ndarray


# ----------------------------------------------------------------------------- geometry


def resample_polyline(points: np.ndarray, spacing: float) -> np.ndarray:
    """Points (N, 2) m -> (M, 2) every `spacing` m of arc length, first point kept.

    Consecutive duplicates are ignored. M = floor(length / spacing) + 1 (1 for a single point).
    """
    xy = _drop_repeats(np.asarray(points, np.float64)[:, :2])
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    stations = np.arange(int(np.floor(along[-1] / spacing + 1e-9)) + 1) * spacing
    return np.stack([np.interp(stations, along, xy[:, 0]),
                     np.interp(stations, along, xy[:, 1])], axis=-1)


def smooth_polyline(xy: np.ndarray, window: int) -> np.ndarray:
    """Moving average of (N, 2) points over `window` samples (odd, >= 1).

    Ends are padded by point reflection (2 p0 - p_k), so straight lines stay exact and the end
    points stay fixed.
    """
    half = min(window // 2, len(xy) - 1)
    if half <= 0:
        return xy.copy()
    head = 2.0 * xy[0] - xy[half:0:-1]
    tail = 2.0 * xy[-1] - xy[-2:-half - 2:-1]
    padded = np.concatenate([head, xy, tail])
    kernel = np.full(2 * half + 1, 1.0 / (2 * half + 1))
    return np.stack([np.convolve(padded[:, k], kernel, mode="valid") for k in range(2)], -1)


def heading_and_curvature(xy: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Yaw (N,) rad and curvature (N,) 1/m of points (N, 2) spaced `spacing` m apart.

    Yaw from consecutive differences (the last sample repeats the previous one), curvature
    from the change of the unwrapped yaw per metre, averaged over CURVATURE_SMOOTHING_SAMPLES.
    """
    if len(xy) < 2:
        return np.zeros(len(xy)), np.zeros(len(xy))
    delta = np.diff(xy, axis=0)
    segment_yaw = np.unwrap(np.arctan2(delta[:, 1], delta[:, 0]))  # (N - 1,)
    yaw = np.concatenate([segment_yaw, segment_yaw[-1:]])
    # The heading turns at the inner samples; the two end samples copy their neighbour.
    turn = np.diff(segment_yaw) / spacing  # (N - 2,) at samples 1 .. N - 2
    kappa = np.pad(turn, 1, mode="edge") if len(turn) else np.zeros(len(xy))
    width = min(CURVATURE_SMOOTHING_SAMPLES, len(kappa))
    padded = np.pad(kappa, (width // 2, width - 1 - width // 2), mode="edge")
    kappa = np.convolve(padded, np.full(width, 1.0 / width), mode="valid")
    return wrap_angle(yaw), kappa


def cubic_bezier(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray, p3: np.ndarray,
                 num: int) -> np.ndarray:
    """`num` points (num, 2) of the cubic Bezier with control points p0..p3 (2,), t in [0, 1]."""
    t = np.linspace(0.0, 1.0, num)[:, None]
    u = 1.0 - t
    return u ** 3 * p0 + 3 * u ** 2 * t * p1 + 3 * u * t ** 2 * p2 + t ** 3 * p3


def _drop_repeats(xy: np.ndarray) -> np.ndarray:
    step = xy[1:] - xy[:-1]
    keep = np.concatenate([[True], np.einsum("ij,ij->i", step, step) > 1e-12])
    return xy[keep]


def _end_headings(lines: list[np.ndarray]) -> np.ndarray:
    """(L, 2) headings (rad) at the start and end of each line (N_i >= 2, no repeats), each
    over HEADING_SPAN_M of arc length (or the whole line when shorter). Vectorised."""
    sizes = np.array([len(line) for line in lines])
    first = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    last = first + sizes - 1
    points = np.concatenate(lines)
    step = np.linalg.norm(np.diff(points, axis=0), axis=1)
    along = np.concatenate([[0.0], np.cumsum(step)])
    along = along - np.repeat(along[first], sizes)  # arc length within each line
    lane = np.repeat(np.arange(len(lines)), sizes)
    key = lane * 1e7 + along  # sorted: lines in order, arc length ascending within each
    length = along[last]
    k_start = np.minimum(np.searchsorted(key, np.arange(len(lines)) * 1e7 + HEADING_SPAN_M), last)
    k_end = np.maximum(np.searchsorted(key, np.arange(len(lines)) * 1e7 + length
                                       - HEADING_SPAN_M, side="right") - 1, first)
    start, end = points[k_start] - points[first], points[last] - points[k_end]
    return np.stack([np.arctan2(start[:, 1], start[:, 0]), np.arctan2(end[:, 1], end[:, 0])], -1)


def _line_lengths(lines: list[np.ndarray]) -> np.ndarray:
    """(L,) arc length (m) of each line (N_i, 2); 0 for lines of fewer than two points."""
    if not lines:
        return np.zeros(0)
    sizes = np.array([len(line) for line in lines])
    if sizes.sum() < 2:
        return np.zeros(len(lines))
    points = np.concatenate(lines)
    lane = np.repeat(np.arange(len(lines)), sizes)
    inner = lane[1:] == lane[:-1]  # steps inside a line, not the jumps between lines
    step = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.bincount(lane[:-1][inner], weights=step[inner], minlength=len(lines))


def _nearest_distance(points: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """For points (N, 2), the distance (N,) m to the nearest of targets (M, 2), M >= 1.

    Uses |a|^2 + |b|^2 - 2 a.b (one matmul); callers pass ego-centred coordinates, so the
    cancellation error stays far below a millimetre.
    """
    squared = (np.sum(points ** 2, axis=1)[:, None] + np.sum(targets ** 2, axis=1)[None, :]
               - 2.0 * points @ targets.T)
    return np.sqrt(np.maximum(np.min(squared, axis=1), 0.0))


# ----------------------------------------------------------------------------- input checks


def _check_polylines(polylines: Sequence[np.ndarray]) -> list[np.ndarray]:
    cleaned = []
    for i, line in enumerate(polylines):
        arr = np.asarray(line, np.float64)
        if arr.ndim != 2 or arr.shape[1] < 2:
            raise ValueError(f"polylines[{i}] has shape {arr.shape}, expected (N, 2+) x, y")
        if not np.all(np.isfinite(arr[:, :2])):
            raise ValueError(f"polylines[{i}] (shape (N, 2+)) contains NaN or Inf")
        cleaned.append(_drop_repeats(arr[:, :2]) if len(arr) else arr[:, :2])
    return cleaned


def _check_array(value, name: str, shape: tuple) -> np.ndarray:
    arr = np.asarray(value, np.float64)
    if arr.ndim != len(shape) or any(s is not None and s != v for s, v in zip(shape, arr.shape)):
        text = str(tuple("n" if s is None else s for s in shape)).replace("'", "")
        raise ValueError(f"{name} has shape {arr.shape}, expected {text}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or Inf")
    return arr


def _check_successors(successors: Sequence[Sequence[int]] | None, count: int) -> None:
    if successors is None:
        return
    if len(successors) != count:
        raise ValueError(f"successors has {len(successors)} entries, expected one list per "
                         f"polyline ({count})")
    for i, row in enumerate(successors):
        _check_lane_ids(row, count, f"successors[{i}]")


def _check_lane_ids(ids: Sequence[int] | None, count: int, name: str) -> None:
    if ids is None:
        return
    bad = [j for j in ids if not 0 <= int(j) < count]
    if bad:
        raise ValueError(f"{name} holds lane indices {bad} outside [0, {count})")


# ----------------------------------------------------------------------------- connectivity


def geometric_successors(polylines: Sequence[np.ndarray], *,
                         max_gap: float = SUCCESSOR_MAX_GAP_M,
                         max_heading_diff: float = SUCCESSOR_MAX_HEADING_DIFF) -> list[list[int]]:
    """Infer lane successors from geometry alone.

    Lane j succeeds lane i (i != j) when j's first point lies within `max_gap` m of i's last
    point and the heading at j's start (over its first HEADING_SPAN_M) differs from the
    heading at i's end by at most `max_heading_diff` rad.
    Args: polylines: L centre lines (N_i, 2+) x, y in metres (any planar frame); lines of
      fewer than two distinct points get no links.
    Returns: L lists of successor indices, ascending.
    """
    return _successors_of(_check_polylines(polylines), max_gap, max_heading_diff)


def _successors_of(lines: list[np.ndarray], max_gap: float = SUCCESSOR_MAX_GAP_M,
                   max_heading_diff: float = SUCCESSOR_MAX_HEADING_DIFF) -> list[list[int]]:
    """geometric_successors for checked (N_i, 2) lines without repeated points."""
    usable = np.array([len(line) >= 2 for line in lines], bool)
    count = len(lines)
    if not usable.any():
        return [[] for _ in lines]
    ids = np.flatnonzero(usable)
    kept = [lines[i] for i in ids]
    starts = np.stack([line[0] for line in kept])
    ends = np.stack([line[-1] for line in kept])
    headings = _end_headings(kept)
    # Pairs near in position first (L x L scalars), the heading test only on those.
    gap2 = ((ends[:, None, 0] - starts[None, :, 0]) ** 2
            + (ends[:, None, 1] - starts[None, :, 1]) ** 2)  # end of a -> start of b
    a, b = np.nonzero(gap2 <= max_gap ** 2)
    turn = np.abs(wrap_angle(headings[b, 0] - headings[a, 1]))
    successors: list[list[int]] = [[] for _ in range(count)]
    for i, j in zip(a[(turn <= max_heading_diff) & (a != b)],
                    b[(turn <= max_heading_diff) & (a != b)]):
        successors[ids[i]].append(int(ids[j]))
    return successors


# ----------------------------------------------------------------------------- lane chains


def _lane_chains(start: int, reach_start: float, lengths: np.ndarray,
                 successors: Sequence[Sequence[int]], route: set[int], usable: np.ndarray
                 ) -> list[list[int]]:
    """Depth-first lane sequences from `start` until MAX_PATH_LENGTH_M or a dead end.

    reach_start: lane length (m) left ahead of the ego on the start lane. Loops are cut; at a
    fork, route successors are followed when there are any. At most MAX_CHAINS sequences.
    """
    chains: list[list[int]] = []
    stack = [([start], reach_start)]
    while stack and len(chains) < MAX_CHAINS:
        chain, reach = stack.pop()
        options = [j for j in successors[chain[-1]] if usable[j] and j not in chain]
        on_route = [j for j in options if j in route]
        options = on_route or options
        if reach >= MAX_PATH_LENGTH_M or not options:
            chains.append(chain)
            continue
        for j in reversed(options):  # the first successor is explored first
            stack.append((chain + [j], reach + lengths[j]))
    return chains


def smoothed_lane(line: np.ndarray, spacing: float) -> np.ndarray:
    """A lane (N, 2) resampled every `spacing` m and smoothed, (M, 2).

    Two moving-average passes over max(SMOOTHING_WINDOW_M, SMOOTHING_VERTEX_SPANS x the median
    vertex spacing): the feature files' lane vertices jitter by about 0.1 m, and sparse
    vertices (long straight lanes) need a wider window to remove it.
    """
    step = np.linalg.norm(np.diff(line, axis=0), axis=1)
    width_m = max(SMOOTHING_WINDOW_M, SMOOTHING_VERTEX_SPANS * float(np.median(step)))
    window = int(round(width_m / spacing)) | 1
    dense = resample_polyline(line, spacing)
    return smooth_polyline(smooth_polyline(dense, window), window)


class _LaneCache:
    """Smoothed dense lanes, computed on first use (most lanes are never needed)."""

    def __init__(self, lines: list[np.ndarray], spacing: float):
        self.lines, self.spacing = lines, spacing
        self.dense: dict[int, np.ndarray] = {}

    def __getitem__(self, i: int) -> np.ndarray:
        if i not in self.dense:
            self.dense[i] = smoothed_lane(self.lines[i], self.spacing)
        return self.dense[i]


def _chain_centreline(chain: list[int], lanes: _LaneCache, spacing: float) -> np.ndarray:
    """The chained lanes as one centre line (N, 2) every `spacing` m.

    One more SMOOTHING_WINDOW_M pass rounds the kinks where lanes meet.
    """
    joined = resample_polyline(np.concatenate([lanes[i] for i in chain]), spacing)
    return smooth_polyline(joined, int(round(SMOOTHING_WINDOW_M / spacing)) | 1)


def _start_lanes(lanes: _LaneCache, usable: np.ndarray, candidates: Sequence[int],
                 ego: np.ndarray, spacing: float) -> list[tuple[int, int, float]]:
    """Lanes the ego can start on: (lane, index of the ego's projection on the smoothed dense
    lane, distance m)."""
    candidates = [int(i) for i in candidates if usable[i]]
    if not candidates:
        return []
    # Cheap reject before resampling: no vertex anywhere near the ego.
    lines = [lanes.lines[i] for i in candidates]
    sizes = np.array([len(line) for line in lines])
    points = np.concatenate(lines)
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    nearest = np.minimum.reduceat(np.linalg.norm(points - ego[:2], axis=1), offsets)
    step = np.concatenate([np.linalg.norm(np.diff(points, axis=0), axis=1), [0.0]])
    step[offsets[1:] - 1] = 0.0  # the jumps from one lane's end to the next lane's start
    longest = np.maximum.reduceat(step, offsets)
    found = []
    for i, close in zip(candidates, nearest <= START_MAX_DISTANCE_M + longest):
        if not close:
            continue
        dense = lanes[i]
        dist = np.linalg.norm(dense - ego[:2], axis=1)
        k = int(np.argmin(dist))
        if dist[k] > START_MAX_DISTANCE_M or k >= len(dense) - 1 - int(0.5 / spacing):
            continue  # too far, or the ego is at / past the lane's end
        step = dense[min(k + 1, len(dense) - 1)] - dense[max(k - 1, 0)]
        lane_yaw = np.arctan2(step[1], step[0])
        if abs(wrap_angle(lane_yaw - ego[2])) > START_MAX_HEADING_DIFF:
            continue
        found.append((int(i), k, float(dist[k])))
    return found


# ----------------------------------------------------------------------------- candidates


def _bezier_join(centre: np.ndarray, j: int, ego: np.ndarray, spacing: float) -> np.ndarray:
    """Dense points (n, 2) of the cubic Bezier from the ego pose to centre[j], tangent to both.

    The control arms are a third of the chord, the usual choice for a smooth S-shaped join.
    """
    tangent = centre[min(j + 1, len(centre) - 1)] - centre[max(j - 1, 0)]
    tangent = tangent / max(np.linalg.norm(tangent), 1e-9)
    start, end = ego[:2], centre[j]
    arm = np.linalg.norm(end - start) / 3.0
    heading = np.array([np.cos(ego[2]), np.sin(ego[2])])
    num = max(int(np.ceil(3.0 * arm / (0.25 * spacing))), 8)
    return cubic_bezier(start, start + arm * heading, end - arm * tangent, end, num)


def _best_join(centre: np.ndarray, k0: int, ego: np.ndarray, obstacles: np.ndarray,
               spacing: float) -> tuple[float, np.ndarray] | None:
    """Cheapest (cost, path (M, 2)) over the join targets of one chain's centre line (N, 2).

    k0 is the ego's projection on the centre line. Only the first COST_WINDOW_M of each
    candidate is built to score it; past the join the path is the centre line itself, so its
    lateral offset there is zero and its obstacle test is shared (`blocked_from`).
    """
    window = int(round(COST_WINDOW_M / spacing))
    near = np.zeros(len(centre), bool)
    if len(obstacles):
        near = _nearest_distance(centre, obstacles) <= OBSTACLE_CLEARANCE_M
    blocked_from = np.logical_or.accumulate(near[::-1])[::-1]  # any obstacle at index >= i
    best = None
    for target in JOIN_TARGETS_M:
        j = k0 + int(round(target / spacing))
        if j >= len(centre) - 1:
            break
        curve = resample_polyline(_bezier_join(centre, j, ego, spacing), spacing)
        head = np.concatenate([curve, centre[j + 1: j + 2 + window]])
        _, kappa = heading_and_curvature(head, spacing)
        lateral = _nearest_distance(curve[:window], centre[k0: j + 1]).sum() / window
        blocked = bool(blocked_from[j + 1]) if j + 1 < len(centre) else False
        if len(obstacles):
            blocked |= bool(np.any(_nearest_distance(obstacles, curve) <= OBSTACLE_CLEARANCE_M))
        cost = (OBSTACLE_WEIGHT * blocked + LATERAL_WEIGHT * lateral
                + CURVATURE_WEIGHT * np.abs(kappa[:window + 1]).sum())
        if best is None or cost < best[0]:
            best = (float(cost), j, curve)
    if best is None:
        return None
    cost, j, curve = best
    path = resample_polyline(np.concatenate([curve, centre[j + 1:]]), spacing)
    return cost, path[: int(round(MAX_PATH_LENGTH_M / spacing)) + 1]


def _straight_cost(path: np.ndarray, obstacles: np.ndarray) -> float:
    """Path cost of the straight fallback (obstacle term only: no lane, no curvature)."""
    if not len(obstacles):
        return 0.0
    return OBSTACLE_WEIGHT * float(np.any(_nearest_distance(obstacles, path)
                                          <= OBSTACLE_CLEARANCE_M))


def _straight_path(ego: np.ndarray, spacing: float) -> np.ndarray:
    """MAX_PATH_LENGTH_M straight ahead of the ego pose, (M, 2)."""
    stations = np.arange(int(round(MAX_PATH_LENGTH_M / spacing)) + 1) * spacing
    return ego[:2] + stations[:, None] * np.array([np.cos(ego[2]), np.sin(ego[2])])


def _is_duplicate(path: np.ndarray, kept: list[np.ndarray]) -> bool:
    """Whether `path` runs within DUPLICATE_DISTANCE_M of a kept path over their common length."""
    for other in kept:
        m = min(len(path), len(other))
        if np.max(np.linalg.norm(path[:m] - other[:m], axis=1)) < DUPLICATE_DISTANCE_M:
            return True
    return False


# ----------------------------------------------------------------------------- entry points


def build_paths_from_polylines(polylines: Sequence[np.ndarray],
                               successors: Sequence[Sequence[int]] | None,
                               start_candidates: Sequence[int] | None,
                               ego_pose: np.ndarray,
                               obstacles: np.ndarray | None, *,
                               scene_cfg: SceneConfig, planner_cfg: PlannerConfig,
                               route_lanes: Sequence[int] | None = None,
                               route_first: bool = False) -> ReferencePaths:
    """Reference paths from lane centre lines (module docstring for the method and cost).

    Args:
      polylines: L lane centre lines, each (N_i, 2+) x, y in metres, in driving direction.
      successors: L lists of successor lane indices; None infers them (geometric_successors).
      start_candidates: lanes the ego may start on (the route); None = every lane. When none
        of them is near the ego, every lane is tried before the straight fallback.
      ego_pose: (3,) x, y (m), yaw (rad) in the frame of the polylines.
      obstacles: (n, 2) x, y (m) of obstacles, or None.
      route_lanes: lanes preferred at forks (default: start_candidates).
      route_first: add the off-route term to the cost (needs route lanes; off by default,
        which reproduces the reference's paths).
    Returns: ReferencePaths with P = scene_cfg.num_paths, S = scene_cfg.path_samples, in the
      frame of the inputs. Raises ValueError naming the bad argument and its expected shape.
    """
    lines = _check_polylines(polylines)
    ego = _check_array(ego_pose, "ego_pose", (3,))
    obstacles = (np.zeros((0, 2)) if obstacles is None
                 else _check_array(obstacles, "obstacles", (None, 2)))
    _check_successors(successors, len(lines))
    _check_lane_ids(start_candidates, len(lines), "start_candidates")
    _check_lane_ids(route_lanes, len(lines), "route_lanes")
    spacing = float(planner_cfg.path_spacing)
    if successors is None:
        successors = _successors_of(lines)
    # Work around the ego (world coordinates can be large); shift back when packing.
    origin = ego[:2].copy()
    lines = [line - origin for line in lines]
    obstacles = obstacles - origin
    ego = np.array([0.0, 0.0, ego[2]])
    lengths = _line_lengths(lines)
    usable = lengths >= MIN_LANE_LENGTH_M
    lanes = _LaneCache(lines, spacing)
    everyone = range(len(lines))
    allowed = everyone if start_candidates is None else start_candidates
    starts = _start_lanes(lanes, usable, allowed, ego, spacing)
    if not starts and start_candidates is not None:
        starts = _start_lanes(lanes, usable, everyone, ego, spacing)
    route = set(int(j) for j in (route_lanes if route_lanes is not None
                                 else start_candidates or []))
    candidates = _candidates(starts, lanes, lengths, successors, route, usable, ego,
                             obstacles, spacing, route_first=route_first and bool(route))
    if not candidates:
        straight = _straight_path(ego, spacing)
        candidates = [(_straight_cost(straight, obstacles), straight)]
    kept = _select(candidates, scene_cfg.num_paths, spacing)
    return _pack([(cost, path + origin) for cost, path in kept], scene_cfg, spacing)


def _candidates(starts, lanes, lengths, successors, route, usable, ego, obstacles,
                spacing, *, route_first: bool = False) -> list[tuple[float, np.ndarray]]:
    """(cost, path (M, 2)) of the cheapest join for every lane chain from every start lane
    (plus the off-route term when route_first)."""
    found = []
    keep = int(round(MAX_PATH_LENGTH_M / spacing)) + 1
    for lane, k_on_lane, _ in starts:
        reach = lengths[lane] - k_on_lane * spacing
        for chain in _lane_chains(lane, reach, lengths, successors, route, usable):
            centre = _chain_centreline(chain, lanes, spacing)
            # The projection on the chain's own (re-smoothed) centre line, near the start lane's.
            near = slice(max(k_on_lane - 20, 0), min(k_on_lane + 21, len(centre)))
            k0 = near.start + int(np.argmin(np.linalg.norm(centre[near] - ego[:2], axis=1)))
            best = _best_join(centre[: k0 + keep], k0, ego, obstacles, spacing)
            if best is not None and route_first:
                best = (best[0] + OFF_ROUTE_WEIGHT * _off_route_m(chain, reach, lengths, route)
                        / MAX_PATH_LENGTH_M, best[1])
            if best is not None:
                found.append(best)
    return found


def _off_route_m(chain: list[int], reach_start: float, lengths: np.ndarray,
                 route: set[int]) -> float:
    """Metres (<= MAX_PATH_LENGTH_M) of a chain ahead of the ego from its first lane that
    is not on the route; reach_start: length of the start lane left ahead of the ego."""
    reach = np.cumsum([reach_start] + [lengths[j] for j in chain[1:]])  # end of each lane
    begins = np.concatenate([[0.0], reach[:-1]])
    off = [b for lane, b in zip(chain, begins) if lane not in route]
    if not off:
        return 0.0
    return float(max(0.0, min(reach[-1], MAX_PATH_LENGTH_M) - min(off[0], MAX_PATH_LENGTH_M)))


def _select(candidates: list[tuple[float, np.ndarray]], count: int, spacing: float
            ) -> list[tuple[float, np.ndarray]]:
    """Keep long paths when any exists, drop duplicates, return the `count` cheapest."""
    lengths = [(len(path) - 1) * spacing for _, path in candidates]
    if max(lengths) >= MIN_PATH_LENGTH_M - 1e-6:
        candidates = [c for c, length in zip(candidates, lengths)
                      if length >= MIN_PATH_LENGTH_M - 1e-6]
    # Cheapest first; among equal costs the longer path (a prefix is a duplicate of it).
    candidates = sorted(candidates, key=lambda c: (c[0], -len(c[1])))
    kept: list[tuple[float, np.ndarray]] = []
    for cost, path in candidates:
        if not _is_duplicate(path, [p for _, p in kept]):
            kept.append((cost, path))
        if len(kept) == count:
            break
    return kept


def _pack(kept: list[tuple[float, np.ndarray]], scene_cfg: SceneConfig,
          spacing: float) -> ReferencePaths:
    """Fixed arrays (P, S, 4) etc. from the kept (cost, path (M, 2)) pairs."""
    num, samples = scene_cfg.num_paths, scene_cfg.path_samples
    paths = np.zeros((num, samples, 4), np.float32)
    valid = np.zeros((num, samples), bool)
    cost = np.full((num,), np.inf, np.float32)
    length = np.zeros((num,), np.float32)
    for p, (path_cost, xy) in enumerate(kept):
        xy = xy[:samples]
        yaw, kappa = heading_and_curvature(xy, spacing)
        paths[p, : len(xy)] = np.concatenate([xy, yaw[:, None], kappa[:, None]], axis=1)
        valid[p, : len(xy)] = True
        cost[p] = path_cost
        length[p] = (len(xy) - 1) * spacing
    return ReferencePaths(paths=paths, valid=valid, cost=cost, length_m=length)


STATIC_OBSTACLE_SPEED = 0.5  # m/s


def build_reference_paths(scene, *, scene_cfg: SceneConfig,
                          planner_cfg: PlannerConfig) -> ReferencePaths:
    """Reference paths of one unbatched nuPlan Scene (ego frame, ego at the origin).

    Route lanes (scene.route_lanes with route_lanes_valid) are the start candidates and are
    preferred at forks; scene.lanes add connectivity beyond the route (copies of route lanes
    are dropped); successors are rebuilt geometrically. Obstacles are the valid agents that
    stand still at t = 0 (speed < STATIC_OBSTACLE_SPEED; moving traffic is the predictor's
    business, and the ScenarioNet converter uses the same rule).
    Returns ReferencePaths (P, S) per scene_cfg.
    """
    route = _valid_lines(scene.route_lanes, scene.route_lanes_valid)
    copies = _copies(scene.lanes, scene.lanes_valid, scene.route_lanes, scene.route_lanes_valid)
    lanes = _valid_lines(np.asarray(scene.lanes)[~copies], np.asarray(scene.lanes_valid)[~copies])
    present = np.asarray(scene.agents_past, np.float64)[:, -1]
    still = np.hypot(present[:, 3], present[:, 4]) < STATIC_OBSTACLE_SPEED
    obstacles = present[np.asarray(scene.agents_valid, bool) & still, :2]
    ego = np.asarray(scene.ego_past, np.float64)[-1, :3]
    route_ids = list(range(len(route)))
    return build_paths_from_polylines(route + lanes, None, route_ids, ego, obstacles,
                                      scene_cfg=scene_cfg, planner_cfg=planner_cfg)


def _valid_lines(points: np.ndarray, valid: np.ndarray) -> list[np.ndarray]:
    """The valid points (N_i, 2) of each padded polyline (R, Q, 2+), empty ones dropped."""
    points, valid = np.asarray(points, np.float64), np.asarray(valid, bool)
    lines = [points[i, valid[i], :2] for i in range(points.shape[0])]
    return [line for line in lines if len(line) >= 2]


def _copies(lanes, lanes_valid, route, route_valid, tol: float = 0.05) -> np.ndarray:
    """(L,) bool: lane l repeats some route lane point for point (within `tol` m)."""
    lanes, route = np.asarray(lanes)[..., :2], np.asarray(route)[..., :2]
    if lanes.shape[1] != route.shape[1]:
        return np.zeros(lanes.shape[0], bool)
    same_mask = np.all(np.asarray(lanes_valid)[:, None] == np.asarray(route_valid)[None], -1)
    close = np.all(np.abs(lanes[:, None] - route[None]) < tol, axis=(-2, -1))
    return np.any(same_mask & close & np.any(route_valid, -1)[None], axis=1)

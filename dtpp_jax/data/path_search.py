"""Candidate reference paths (host side, numpy): start lanes, lane chains along successors,
Bezier joins from the ego with their costs, and the choice of the kept paths (steps 2-5 of
the method in dtpp_jax.data.paths, whose constants live here).

Units: metres, radians, curvature in 1/m.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from dtpp_jax.data.polylines import (cubic_bezier, heading_and_curvature, nearest_distance,
                                     resample_polyline, smooth_polyline)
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
DUPLICATE_DISTANCE_M = 0.3
MAX_CHAINS = 64


# ----------------------------------------------------------------------------- lane chains


def lane_chains(start: int, reach_start: float, lengths: np.ndarray,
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


class LaneCache:
    """Smoothed dense lanes, computed on first use (most lanes are never needed)."""

    def __init__(self, lines: list[np.ndarray], spacing: float):
        self.lines, self.spacing = lines, spacing
        self.dense: dict[int, np.ndarray] = {}

    def __getitem__(self, i: int) -> np.ndarray:
        if i not in self.dense:
            self.dense[i] = smoothed_lane(self.lines[i], self.spacing)
        return self.dense[i]


def chain_centreline(chain: list[int], lanes: LaneCache, spacing: float) -> np.ndarray:
    """The chained lanes as one centre line (N, 2) every `spacing` m.

    One more SMOOTHING_WINDOW_M pass rounds the kinks where lanes meet.
    """
    joined = resample_polyline(np.concatenate([lanes[i] for i in chain]), spacing)
    return smooth_polyline(joined, int(round(SMOOTHING_WINDOW_M / spacing)) | 1)


def start_lanes(lanes: LaneCache, usable: np.ndarray, candidates: Sequence[int],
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
        near = nearest_distance(centre, obstacles) <= OBSTACLE_CLEARANCE_M
    blocked_from = np.logical_or.accumulate(near[::-1])[::-1]  # any obstacle at index >= i
    best = None
    for target in JOIN_TARGETS_M:
        j = k0 + int(round(target / spacing))
        if j >= len(centre) - 1:
            break
        curve = resample_polyline(_bezier_join(centre, j, ego, spacing), spacing)
        head = np.concatenate([curve, centre[j + 1: j + 2 + window]])
        _, kappa = heading_and_curvature(head, spacing)
        lateral = nearest_distance(curve[:window], centre[k0: j + 1]).sum() / window
        blocked = bool(blocked_from[j + 1]) if j + 1 < len(centre) else False
        if len(obstacles):
            blocked |= bool(np.any(nearest_distance(obstacles, curve) <= OBSTACLE_CLEARANCE_M))
        cost = (OBSTACLE_WEIGHT * blocked + LATERAL_WEIGHT * lateral
                + CURVATURE_WEIGHT * np.abs(kappa[:window + 1]).sum())
        if best is None or cost < best[0]:
            best = (float(cost), j, curve)
    if best is None:
        return None
    cost, j, curve = best
    path = resample_polyline(np.concatenate([curve, centre[j + 1:]]), spacing)
    return cost, path[: int(round(MAX_PATH_LENGTH_M / spacing)) + 1]


def straight_cost(path: np.ndarray, obstacles: np.ndarray) -> float:
    """Path cost of the straight fallback (obstacle term only: no lane, no curvature)."""
    if not len(obstacles):
        return 0.0
    return OBSTACLE_WEIGHT * float(np.any(nearest_distance(obstacles, path)
                                          <= OBSTACLE_CLEARANCE_M))


def straight_path(ego: np.ndarray, spacing: float) -> np.ndarray:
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


def join_candidates(starts, lanes, lengths, successors, route, usable, ego, obstacles,
                    spacing, *, route_first: bool = False) -> list[tuple[float, np.ndarray]]:
    """(cost, path (M, 2)) of the cheapest join for every lane chain from every start lane
    (plus the off-route term when route_first)."""
    found = []
    keep = int(round(MAX_PATH_LENGTH_M / spacing)) + 1
    for lane, k_on_lane, _ in starts:
        reach = lengths[lane] - k_on_lane * spacing
        for chain in lane_chains(lane, reach, lengths, successors, route, usable):
            centre = chain_centreline(chain, lanes, spacing)
            # The projection on the chain's own (re-smoothed) centre line, near the start lane's.
            near = slice(max(k_on_lane - 20, 0), min(k_on_lane + 21, len(centre)))
            k0 = near.start + int(np.argmin(np.linalg.norm(centre[near] - ego[:2], axis=1)))
            best = _best_join(centre[: k0 + keep], k0, ego, obstacles, spacing)
            if best is not None and route_first:
                best = (best[0] + OFF_ROUTE_WEIGHT * off_route_m(chain, reach, lengths, route)
                        / MAX_PATH_LENGTH_M, best[1])
            if best is not None:
                found.append(best)
    return found


def off_route_m(chain: list[int], reach_start: float, lengths: np.ndarray,
                route: set[int]) -> float:
    """Metres (<= MAX_PATH_LENGTH_M) of a chain ahead of the ego from its first lane that
    is not on the route; reach_start: length of the start lane left ahead of the ego."""
    reach = np.cumsum([reach_start] + [lengths[j] for j in chain[1:]])  # end of each lane
    begins = np.concatenate([[0.0], reach[:-1]])
    off = [b for lane, b in zip(chain, begins) if lane not in route]
    if not off:
        return 0.0
    return float(max(0.0, min(reach[-1], MAX_PATH_LENGTH_M) - min(off[0], MAX_PATH_LENGTH_M)))


def select_paths(candidates: list[tuple[float, np.ndarray]], count: int, spacing: float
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

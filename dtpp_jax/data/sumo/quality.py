"""How well the recorded drivers of one scenario drive (host side, numpy), from the exported
ScenarioNet dict alone, so it checks the recording and the export together.

  driving_quality(scenario) -> DrivingQuality   speeding, time gaps, box overlaps

Definitions (every vehicle and cyclist track, at every valid step):
- speed limit: that of the nearest lane feature whose direction is within 45 deg of the
  heading (lane connectors carry nuPlan's limit, the largest of the lanes they join);
- time gap: for a follower faster than MIN_GAP_SPEED_MPS, the bumper-to-bumper distance to the
  nearest vehicle ahead of it (centre ahead, boxes overlapping sideways, heading within 30 deg)
  divided by the follower's speed (s);
- overlap: two boxes (any two tracks, pedestrians included) intersect (separating axis test).
"""
from __future__ import annotations

import dataclasses

import numpy as np

MIN_GAP_SPEED_MPS = 2.0  # time gaps of crawling or standing cars say nothing
_SAME_DIRECTION_COS = np.cos(np.radians(30.0))
_LANE_DIRECTION_COS = np.cos(np.radians(45.0))


@dataclasses.dataclass(frozen=True)
class DrivingQuality:
    """max_overspeed_mps: largest speed above the limit (m/s; <= 0 when nobody speeds);
    time_gaps_s: (G,) every follower's time gap (s) at every step it follows someone;
    overlaps: (step, id, id) of every pair of intersecting boxes."""

    max_overspeed_mps: float
    time_gaps_s: np.ndarray
    overlaps: list


def driving_quality(scenario: dict) -> DrivingQuality:
    """Speeding, time gaps and box overlaps of every track of `scenario` (module docstring)."""
    ids = list(scenario["tracks"])
    tracks = [scenario["tracks"][i] for i in ids]
    position = np.stack([t["state"]["position"][:, :2] for t in tracks]).astype(np.float64)
    heading = np.stack([t["state"]["heading"] for t in tracks]).astype(np.float64)
    speed = np.stack([np.linalg.norm(t["state"]["velocity"], axis=-1) for t in tracks])
    valid = np.stack([t["state"]["valid"] for t in tracks])
    size = np.stack([np.stack([t["state"]["length"], t["state"]["width"]], -1) for t in tracks])
    driven = np.array([t["type"] in ("VEHICLE", "CYCLIST") for t in tracks])
    limits = _speed_limits(scenario["map_features"], position, heading)
    over = np.where(valid & driven[:, None] & np.isfinite(limits), speed - limits, -np.inf)
    gaps, overlaps = [], []
    for step in range(position.shape[1]):
        here = np.flatnonzero(valid[:, step])
        boxes = _corners(position[here, step], heading[here, step], size[here, step])
        for a, b in zip(*np.nonzero(np.triu(_overlapping(boxes), 1))):
            overlaps.append((step, ids[here[a]], ids[here[b]]))
        cars = here[driven[here]]
        gaps += _time_gaps(position[cars, step], heading[cars, step], speed[cars, step],
                           size[cars, step])
    return DrivingQuality(max_overspeed_mps=float(over.max()) if over.size else -np.inf,
                          time_gaps_s=np.asarray(gaps, np.float64), overlaps=overlaps)


def _speed_limits(features: dict, position: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """(N, T) m/s limit of the nearest lane aligned with each heading (inf where none)."""
    points, directions, limits = [], [], []
    for feature in features.values():
        if not feature["type"].startswith("LANE_"):
            continue
        line = np.asarray(feature["polyline"], np.float64)[:, :2]
        step = np.diff(line, axis=0)
        points.append(line[:-1])
        directions.append(step / np.maximum(np.linalg.norm(step, axis=-1, keepdims=True), 1e-9))
        limits.append(np.full(len(step), feature["speed_limit_kmh"] / 3.6))
    points, directions = np.concatenate(points), np.concatenate(directions)
    limits = np.concatenate(limits)
    flat_xy, flat_yaw = position.reshape(-1, 2), heading.reshape(-1)
    out = np.full(len(flat_xy), np.inf)
    for start in range(0, len(flat_xy), 256):
        xy, yaw = flat_xy[start:start + 256], flat_yaw[start:start + 256]
        distance = np.linalg.norm(xy[:, None] - points[None], axis=-1)
        aligned = (np.cos(yaw)[:, None] * directions[None, :, 0]
                   + np.sin(yaw)[:, None] * directions[None, :, 1]) > _LANE_DIRECTION_COS
        distance = np.where(aligned, distance, np.inf)
        nearest = np.argmin(distance, axis=1)
        found = np.isfinite(distance[np.arange(len(xy)), nearest])
        out[start:start + 256] = np.where(found, limits[nearest], np.inf)
    return out.reshape(position.shape[:2])


def _corners(xy: np.ndarray, yaw: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(K, 4, 2) box corners from centres (K, 2), headings (K,), [length, width] (K, 2)."""
    forward = np.stack([np.cos(yaw), np.sin(yaw)], -1)
    left = np.stack([-np.sin(yaw), np.cos(yaw)], -1)
    signs = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], np.float64) / 2.0
    return (xy[:, None] + signs[None, :, :1] * size[:, None, :1] * forward[:, None]
            + signs[None, :, 1:] * size[:, None, 1:] * left[:, None])


def _overlapping(boxes: np.ndarray) -> np.ndarray:
    """(K, K) bool: boxes (K, 4, 2) intersect (no separating axis among their edge normals)."""
    edges = boxes[:, [1, 3]] - boxes[:, [0, 0]]  # two edge directions per box
    axes = edges / np.maximum(np.linalg.norm(edges, axis=-1, keepdims=True), 1e-9)
    projections = np.einsum("kcd,jad->kjac", boxes, axes)  # box k on box j's axes
    low, high = projections.min(-1), projections.max(-1)  # (K, J, 2)
    own = np.arange(len(boxes))
    own_low, own_high = low[own, own], high[own, own]  # box j on its own axes (J, 2)
    separated_on_j = ((high < own_low[None]) | (low > own_high[None])).any(-1)
    return ~(separated_on_j | separated_on_j.T)


def _time_gaps(xy: np.ndarray, yaw: np.ndarray, speed: np.ndarray, size: np.ndarray
               ) -> list[float]:
    """Time gap (s) of each follower faster than MIN_GAP_SPEED_MPS to its nearest leader."""
    gaps = []
    for i in np.flatnonzero(speed > MIN_GAP_SPEED_MPS):
        forward = np.array([np.cos(yaw[i]), np.sin(yaw[i])])
        relative = xy - xy[i]
        ahead = relative @ forward
        sideways = np.abs(relative @ np.array([-forward[1], forward[0]]))
        same_way = np.cos(yaw - yaw[i]) > _SAME_DIRECTION_COS
        leader = (ahead > 0.0) & same_way & (sideways < (size[:, 1] + size[i, 1]) / 2.0)
        leader[i] = False
        if leader.any():
            bumper_gap = ahead[leader] - (size[leader, 0] + size[i, 0]) / 2.0
            gaps.append(float(bumper_gap.min() / speed[i]))
    return gaps

"""Polyline helpers of the reference paths (host side, numpy): resampling, smoothing, heading
and curvature, Bezier joins, input cleaning, and successor links inferred from geometry.

Units: metres, radians, curvature in 1/m (positive = turning left); any planar frame.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from dtpp_jax.geometry import wrap_angle

CURVATURE_SMOOTHING_SAMPLES = 5
SUCCESSOR_MAX_GAP_M = 1.0
SUCCESSOR_MAX_HEADING_DIFF = np.pi / 4
HEADING_SPAN_M = 2.0  # lane end headings are measured over this much arc length


# ----------------------------------------------------------------------------- geometry


def resample_polyline(points: np.ndarray, spacing: float) -> np.ndarray:
    """Points (N, 2) m -> (M, 2) every `spacing` m of arc length, first point kept.

    Consecutive duplicates are ignored. M = floor(length / spacing) + 1 (1 for a single point).
    """
    xy = drop_repeats(np.asarray(points, np.float64)[:, :2])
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


def drop_repeats(xy: np.ndarray) -> np.ndarray:
    step = xy[1:] - xy[:-1]
    keep = np.concatenate([[True], np.einsum("ij,ij->i", step, step) > 1e-12])
    return xy[keep]


def end_headings(lines: list[np.ndarray]) -> np.ndarray:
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


def line_lengths(lines: list[np.ndarray]) -> np.ndarray:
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


def nearest_distance(points: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """For points (N, 2), the distance (N,) m to the nearest of targets (M, 2), M >= 1.

    Uses |a|^2 + |b|^2 - 2 a.b (one matmul); callers pass ego-centred coordinates, so the
    cancellation error stays far below a millimetre.
    """
    squared = (np.sum(points ** 2, axis=1)[:, None] + np.sum(targets ** 2, axis=1)[None, :]
               - 2.0 * points @ targets.T)
    return np.sqrt(np.maximum(np.min(squared, axis=1), 0.0))


def check_polylines(polylines: Sequence[np.ndarray]) -> list[np.ndarray]:
    cleaned = []
    for i, line in enumerate(polylines):
        arr = np.asarray(line, np.float64)
        if arr.ndim != 2 or arr.shape[1] < 2:
            raise ValueError(f"polylines[{i}] has shape {arr.shape}, expected (N, 2+) x, y")
        if not np.all(np.isfinite(arr[:, :2])):
            raise ValueError(f"polylines[{i}] (shape (N, 2+)) contains NaN or Inf")
        cleaned.append(drop_repeats(arr[:, :2]) if len(arr) else arr[:, :2])
    return cleaned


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
    return successors_of(check_polylines(polylines), max_gap, max_heading_diff)


def successors_of(lines: list[np.ndarray], max_gap: float = SUCCESSOR_MAX_GAP_M,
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
    headings = end_headings(kept)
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


def turn_between(line: np.ndarray, following: np.ndarray) -> float:
    """Heading change (rad) from the end of `line` to the start of `following`."""
    a, b = line[-1] - line[-2], following[1] - following[0]
    return float(wrap_angle(np.arctan2(b[1], b[0]) - np.arctan2(a[1], a[0])))

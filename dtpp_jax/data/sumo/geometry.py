"""Small polyline helpers (numpy, metres): densify, offset sideways, SUMO angle conversions."""
from __future__ import annotations

import numpy as np

from dtpp_jax.geometry import wrap_angle


def densify(points: np.ndarray, spacing: float) -> np.ndarray:
    """Insert points so no segment is longer than `spacing` m; (N, 2) -> (N', 2), ends kept."""
    points = np.asarray(points, np.float64)
    if len(points) < 2:
        return points
    pieces = []
    for start, end in zip(points[:-1], points[1:]):
        count = max(1, int(np.ceil(np.linalg.norm(end - start) / spacing)))
        fractions = np.arange(count)[:, None] / count
        pieces.append(start + fractions * (end - start))
    pieces.append(points[-1:])
    return np.concatenate(pieces, axis=0)


def offset(points: np.ndarray, distance: float) -> np.ndarray:
    """Shift a polyline (N, 2) sideways by `distance` m (positive = left of travel direction).

    Each vertex moves along the mean of its adjacent segments' left normals (mitre-free).
    """
    points = np.asarray(points, np.float64)
    segments = np.diff(points, axis=0)
    lengths = np.maximum(np.linalg.norm(segments, axis=-1, keepdims=True), 1e-9)
    normals = np.stack([-segments[:, 1], segments[:, 0]], axis=-1) / lengths
    vertex_normals = np.concatenate([normals[:1], normals[:-1] + normals[1:], normals[-1:]], 0)
    vertex_normals /= np.maximum(np.linalg.norm(vertex_normals, axis=-1, keepdims=True), 1e-9)
    return points + distance * vertex_normals


def with_zeros(points: np.ndarray) -> np.ndarray:
    """(N, 2) -> (N, 3) float32 with z = 0 (the networks are flat)."""
    points = np.asarray(points, np.float64)
    return np.concatenate([points, np.zeros((len(points), 1))], axis=-1).astype(np.float32)


def sumo_angle_to_yaw(angle_deg: np.ndarray) -> np.ndarray:
    """SUMO angle (degrees clockwise from north, +y) -> yaw (radians CCW from +x) in (-pi, pi]."""
    yaw = np.pi / 2.0 - np.radians(np.asarray(angle_deg, np.float64))
    return wrap_angle(yaw)

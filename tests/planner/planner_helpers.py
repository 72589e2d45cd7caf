"""Planner test helpers (plain functions): padded golden paths and synthetic paths."""
import numpy as np

PATH_SAMPLES = 1500  # S, as SceneConfig.path_samples
GOLDEN_PATH_KEYS = ("path/A", "path/B", "path/C")


def pad_paths(rows: list, num_paths: int = 3, num_samples: int = PATH_SAMPLES):
    """Stack float64 path arrays (n_i, 4) into (P, S, 4) f32 + (P, S) bool prefix masks."""
    paths = np.zeros((num_paths, num_samples, 4), np.float32)
    valid = np.zeros((num_paths, num_samples), bool)
    for i, path in enumerate(rows):
        paths[i, : len(path)] = np.asarray(path, np.float32)
        valid[i, : len(path)] = True
    return paths, valid


def arc_path(turn_at: float, radius: float, sign: float, length: float,
             spacing: float = 0.1, num_samples: int = PATH_SAMPLES) -> np.ndarray:
    """Analytic (n, 4) path: straight to `turn_at` m, then an arc of `radius` (sign +1 left)."""
    s = np.arange(min(num_samples, int(round(length / spacing)) + 1)) * spacing
    arc = np.clip(s - turn_at, 0.0, None)
    yaw = sign * arc / radius
    straight = np.minimum(s, turn_at)
    x = straight + radius * np.sin(arc / radius)
    y = sign * radius * (1.0 - np.cos(arc / radius))
    curvature = np.where(s > turn_at, sign / radius, 0.0)
    return np.stack([x, y, yaw, curvature], axis=-1)


def synthetic_paths(lengths=(150.0, 120.0, 80.0)):
    """Straight, left and right paths (lengths in m), padded to (3, S, 4) + masks."""
    rows = [arc_path(200.0, 50.0, 1.0, lengths[0]), arc_path(20.0, 40.0, 1.0, lengths[1]),
            arc_path(20.0, 40.0, -1.0, lengths[2])]
    return pad_paths(rows)

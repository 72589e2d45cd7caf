"""Reader and writer for the original DTPP nuPlan feature files (`.npz`, one scene each).

The format stores no masks (missing = all zeros); masks are derived here, once, at the
boundary. See REFERENCE.md section 1 for the layout.
"""
from __future__ import annotations

import dataclasses
import os
import zipfile
import zlib
from pathlib import Path

import numpy as np

from dtpp_jax.config import PlannerConfig, SceneConfig
from dtpp_jax.scene import GroundTruth, Sample, Scene


class DataFormatError(ValueError):
    """A data file that does not match its format; the message names file, key and shape."""


NUPLAN_KEYS: dict[str, tuple[int | None, ...]] = {
    "ego_agent_past": (21, 7),
    "ego_agent_future": (80, 3),
    "neighbor_agents_past": (20, 21, 11),
    "neighbor_agents_future": (20, 80, 3),
    "map_lanes": (40, 50, 7),
    "map_crosswalks": (5, 30, 3),
    "route_lanes": (10, 50, 3),
}
OPTIONAL_TREE_KEYS: dict[str, tuple[int | None, ...]] = {
    "first_stage_ego_trajectory": (None, 30, 7),
    "second_stage_ego_trajectory": (None, 80, 7),
}


@dataclasses.dataclass(frozen=True)
class NuplanRecord:
    """One loaded feature file.

    sample: the Scene (with reference paths) and its GroundTruth.
    first_stage_trees: (N1, 30, 7) f32 stored stage-1 candidates (x, y, yaw, v, a, kappa, t),
      index 0 closest to the truth; None when the file has none. Same for second_stage (N2, 80, 7).
    """

    path: str
    map_name: str
    token: str
    sample: Sample
    first_stage_trees: np.ndarray | None
    second_stage_trees: np.ndarray | None


def load_nuplan_npz(path: str | os.PathLike, *, cfg: SceneConfig = SceneConfig(),
                    planner_cfg: PlannerConfig = PlannerConfig(),
                    build_paths: bool = True) -> NuplanRecord:
    """Read one DTPP nuPlan feature file into a Scene + GroundTruth (+ stored trees).

    Raises DataFormatError naming the file, the key and the expected shape for a missing
    key, a wrong shape or dtype, NaN/Inf, pickled objects or an unreadable file.
    Reference paths are built from `route_lanes`/`map_lanes` when `build_paths` is set
    (dtpp_jax.data.paths); otherwise they are empty (all invalid).
    """
    path = str(path)
    arrays = _read_arrays(path)
    scene, truth = _arrays_to_sample(arrays, cfg, planner_cfg.default_speed_limit)
    if build_paths:
        from dtpp_jax.data.paths import build_reference_paths

        ref = build_reference_paths(scene, scene_cfg=cfg, planner_cfg=planner_cfg)
        scene = scene.replace(paths=ref.paths, paths_valid=ref.valid)
    sample = Sample(scene=scene, truth=truth).validate(cfg, source=path)
    return NuplanRecord(
        path=path,
        map_name=str(arrays.get("map_name", "")),
        token=str(arrays.get("token", "")),
        sample=sample,
        first_stage_trees=arrays.get("first_stage_ego_trajectory"),
        second_stage_trees=arrays.get("second_stage_ego_trajectory"),
    )


def _read_arrays(path: str) -> dict[str, np.ndarray]:
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise DataFormatError(f"{path}: not a readable .npz file ({err})") from err
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise DataFormatError(f"{path}: not an .npz archive (a single .npy array)")
    with data:
        arrays = {key: _read_member(path, data, key) for key in data.files}
    for key, shape in {**NUPLAN_KEYS, **OPTIONAL_TREE_KEYS}.items():
        if key not in arrays:
            if key in NUPLAN_KEYS:
                raise DataFormatError(f"{path}: missing key {key!r} (expected float32 "
                                      f"array of shape {_shape_text(shape)})")
            continue
        _check_array(path, key, arrays[key], shape)
    for key in ("map_name", "token"):
        if key in arrays:
            arrays[key] = str(arrays[key])
    return arrays


def _shape_text(shape: tuple) -> str:
    return "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"


def _expected_text(key: str) -> str:
    shape = {**NUPLAN_KEYS, **OPTIONAL_TREE_KEYS}.get(key)
    return "a str scalar" if shape is None else f"float32 of shape {_shape_text(shape)}"


def _read_member(path: str, data, key: str) -> np.ndarray:
    """One array of an open archive; pickled objects and damaged members are refused."""
    try:
        return data[key]
    except ValueError as err:
        if "pickle" in str(err):  # object arrays need pickle: refused
            raise DataFormatError(f"{path}: key {key!r} holds pickled objects, which are "
                                  f"refused (expected {_expected_text(key)})") from err
        raise DataFormatError(f"{path}: key {key!r} is damaged and cannot be read (expected "
                              f"{_expected_text(key)}; {err})") from err
    except (OSError, zipfile.BadZipFile, EOFError, KeyError, zlib.error) as err:
        raise DataFormatError(f"{path}: key {key!r} is damaged and cannot be read (expected "
                              f"{_expected_text(key)}; {err})") from err


def _check_array(path: str, key: str, value: np.ndarray, shape: tuple) -> None:
    expected = _shape_text(shape)
    if value.ndim != len(shape) or any(s is not None and s != v
                                       for s, v in zip(shape, value.shape)):
        raise DataFormatError(f"{path}: key {key!r} has shape {value.shape}, expected {expected}")
    if not np.issubdtype(value.dtype, np.floating):
        raise DataFormatError(f"{path}: key {key!r} has dtype {value.dtype}, expected float32 "
                              f"of shape {expected}")
    if not np.all(np.isfinite(value)):
        raise DataFormatError(f"{path}: key {key!r} (shape {expected}) contains NaN or Inf")


def _nonzero(x: np.ndarray) -> np.ndarray:
    return np.any(x != 0, axis=-1)


def _arrays_to_sample(a: dict[str, np.ndarray], cfg: SceneConfig,
                      speed_limit: float) -> tuple[Scene, GroundTruth]:
    # The feature files carry no speed limit: the offline default applies (REFERENCE.md s.3).
    f32 = lambda k: np.asarray(a[k], np.float32)  # noqa: E731
    agents_past = f32("neighbor_agents_past")
    # The reference treats an agent as padding when its present (x, y, heading, vx, vy) is 0.
    agents_valid = _nonzero(agents_past[:, -1, :5])
    agents_past_valid = _nonzero(agents_past) & agents_valid[:, None]
    lanes, crosswalks, route = f32("map_lanes"), f32("map_crosswalks"), f32("route_lanes")
    agents_future = f32("neighbor_agents_future")
    scene = Scene(
        ego_past=f32("ego_agent_past"),
        agents_past=agents_past,
        agents_past_valid=agents_past_valid,
        agents_valid=agents_valid,
        lanes=lanes,
        lanes_valid=_nonzero(lanes[..., :2]),
        crosswalks=crosswalks,
        crosswalks_valid=_nonzero(crosswalks[..., :2]),
        route_lanes=route,
        route_lanes_valid=_nonzero(route[..., :2]),
        paths=np.zeros((cfg.num_paths, cfg.path_samples, 4), np.float32),
        paths_valid=np.zeros((cfg.num_paths, cfg.path_samples), bool),
        speed_limit=np.float32(speed_limit),
    )
    truth = GroundTruth(
        ego_future=f32("ego_agent_future"),
        ego_future_valid=np.ones((cfg.future_steps,), bool),
        agents_future=agents_future,
        agents_future_valid=_nonzero(agents_future) & agents_valid[:, None],
    )
    return scene, truth


def save_nuplan_npz(path: str | os.PathLike, sample: Sample, *, map_name: str = "",
                    token: str = "", first_stage_trees: np.ndarray | None = None,
                    second_stage_trees: np.ndarray | None = None) -> None:
    """Write `sample` in the original's format (masked entries written as zeros).

    The write is atomic: a temporary file is renamed into place.
    """
    s, t = sample.scene, sample.truth
    zero = lambda x, m: np.where(np.asarray(m)[..., None], x, 0).astype(np.float32)  # noqa: E731
    arrays = {
        "map_name": np.asarray(map_name),
        "token": np.asarray(token),
        "ego_agent_past": np.asarray(s.ego_past, np.float32),
        "ego_agent_future": zero(t.ego_future, t.ego_future_valid),
        "neighbor_agents_past": zero(s.agents_past, s.agents_past_valid),
        "neighbor_agents_future": zero(t.agents_future, t.agents_future_valid),
        "map_lanes": zero(s.lanes, s.lanes_valid),
        "map_crosswalks": zero(s.crosswalks, s.crosswalks_valid),
        "route_lanes": zero(s.route_lanes, s.route_lanes_valid),
    }
    if first_stage_trees is not None:
        arrays["first_stage_ego_trajectory"] = np.asarray(first_stage_trees, np.float32)
    if second_stage_trees is not None:
        arrays["second_stage_ego_trajectory"] = np.asarray(second_stage_trees, np.float32)
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


@dataclasses.dataclass
class DirectoryReport:
    """What a directory read kept and skipped (file, reason)."""

    kept: int = 0
    skipped: list[tuple[str, str]] = dataclasses.field(default_factory=list)

    def summary(self) -> str:
        lines = [f"kept {self.kept} file(s), skipped {len(self.skipped)}"]
        lines += [f"  skipped {name}: {reason}" for name, reason in self.skipped]
        return "\n".join(lines)


def load_nuplan_dir(directory: str | os.PathLike, *, cfg: SceneConfig = SceneConfig(),
                    planner_cfg: PlannerConfig = PlannerConfig(), build_paths: bool = True,
                    verbose: bool = True) -> tuple[list[NuplanRecord], DirectoryReport]:
    """Read every `*.npz` in `directory` (sorted); bad files are reported, counted, skipped."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: not a directory of nuPlan .npz files")
    records, report = [], DirectoryReport()
    for file in sorted(directory.glob("*.npz")):
        try:
            records.append(load_nuplan_npz(file, cfg=cfg, planner_cfg=planner_cfg,
                                           build_paths=build_paths))
            report.kept += 1
        except (DataFormatError, ValueError) as err:
            report.skipped.append((str(file), str(err)))
    if verbose and report.skipped:
        print(report.summary())
    return records, report

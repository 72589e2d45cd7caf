"""ScenarioNet scenarios (Waymo, nuScenes `.pkl`) -> Samples (Scene + GroundTruth).

A scenario is read with the safe unpickler, checked and normalised once (`load_scenario`):
every array float64, `valid` a (T,) bool mask, box sizes (T,), geometry given as lists wrapped
into arrays, and values at invalid steps zeroed so NaN never travels on. `scenario_samples` then
cuts fixed-shape samples for any ego track and any current step t0, in the ego frame at t0 with
the layouts of dtpp_jax.scene (REFERENCE.md section 1):

- Ego: the recorded self-driving car (metadata `sdc_id`) unless `ego_id` is given;
  `all_vehicles=True` adds every vehicle valid from t0 to the end of the future window that moves
  more than 2 m in it. ScenarioNet positions are box centres; the ego frame (and the ego's own
  past and future) use the rear axle, `rear_axle_offset_m` (1.461 m, nuPlan's vehicle) behind
  the centre along the heading. Velocities are the recorded centre velocities.
- History: 21 steps (2 s) ending at t0; shorter logs give what exists, masked in
  `agents_past_valid`. Steps where a track is unobserved (or before the log starts) hold the
  nearest later observed state (the reference's rule); the ego history, which has no mask, is
  front-filled the same way with its earliest observed state. Ego velocity and acceleration
  are body-frame values at each step; agent velocities are rotated into the ego frame at t0;
  accelerations and yaw rates are one-sided finite differences between observed steps.
- Future: 80 steps (8 s) after t0; `ego_future_valid` / `agents_future_valid` mask steps that
  are unobserved or beyond the log (zeros there).
- Agents: the 20 tracks (vehicles, pedestrians, cyclists) nearest to the ego at t0 among those
  observed at t0, ordered by distance.
- Lanes: drivable centre lines (not bike lanes) with a point within 80 m, sorted by minimum
  point distance, the first 40; each is cut to the run of its points within 80 m that holds
  its nearest point and resampled to 50 points *by arc length* (the reference resamples by point
  index; arc length keeps the spacing even). Heading = direction of the segment under each
  point. Traffic-light one-hot [green, yellow, red, unknown] from `dynamic_map_states` at t0;
  lanes without a light, and lights not observed at t0, are "unknown", as nuPlan's feature
  builder marks unlit lanes.
- Crosswalks: the 5 nearest polygons within 80 m, their closed outline resampled to 30 points.
- Route: the lanes the ego's recorded *future* drives along (plus their recorded left/right
  neighbours), like nuPlan's route roadblocks. It uses the future: training and offline
  evaluation only. Route lanes (10 x 50) are cut and resampled like lanes.
- Reference paths: dtpp_jax.data.paths.build_paths_from_polylines over the drivable lanes
  within 130 m, with recorded successors (`exit_lanes`/`entry_lanes`) or, where a map has
  none, successors rebuilt from geometry (dtpp_jax.data.connectivity); the route lanes are the
  start candidates; obstacles are the stationary (< 0.5 m/s) vehicles and the cones/barriers
  observed at t0.
- Speed limit: the route lane under the ego at t0 (`speed_limit_kmh` / `speed_limit_mph`, Waymo
  only: nuScenes files carry a placeholder 100 km/h), else planner_cfg.default_speed_limit.
The checks live in data.scenario_format, the stacked arrays in data.scenario_arrays, the
per-sample parts (and the radii and matching thresholds above) in data.scene_features.
"""
from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Mapping

import numpy as np

from dtpp_jax.config import PlannerConfig, SceneConfig
from dtpp_jax.data import safe_pickle
from dtpp_jax.data.scenario_arrays import Lanes, Tracks, stack_lanes, stack_tracks, time_step
from dtpp_jax.data.scenario_format import (CROSSWALK_TYPE, DRIVABLE_LANE_TYPES, REAR_AXLE_OFFSET_M,
                                          normalise_scenario)
from dtpp_jax.data.scene_features import (EgoFrame, LocalLanes, agent_history,
                                          crosswalk_features, ego_history, future_poses,
                                          lane_features, nearest_agents, pad_rows, rear_axle,
                                          route_lanes, with_paths)
from dtpp_jax.scene import GroundTruth, Sample, Scene

MIN_MOTION_M = 2.0  # all_vehicles: a vehicle must move more than this in its window


# ----------------------------------------------------------------------------- loading


def load_scenario(path: str | os.PathLike) -> dict:
    """Read and check one ScenarioNet `.pkl` without running code from it.

    Returns the normalised scenario dict (see `normalise_scenario`). Raises ScenarioFormatError
    (a ValueError) naming the file and the key for missing or malformed content, and
    safe_pickle.UnsafePickleError / CorruptPickleError for unsafe or unreadable pickles.
    """
    source = os.fspath(path)
    return normalise_scenario(safe_pickle.load(source), source=source)


# ----------------------------------------------------------------------- prepared arrays


@dataclasses.dataclass(frozen=True)
class Window:
    """One sample to cut: the ego track and the current step index t0."""

    ego_id: str
    t0: int


@dataclasses.dataclass(frozen=True)
class PreparedScenario:
    """A normalised scenario with its tracks and map stacked for fast sample cutting."""

    source: str
    scenario_id: str
    steps: int
    sdc_id: str | None
    current_index: int | None
    tracks: Tracks
    lanes: Lanes
    crosswalks: list[np.ndarray]  # C x (N_i, 2) outlines, world frame
    # The normalised map features (feature id -> dict), for geometry read on demand (lane
    # widths, road edges: dtpp_jax.sim.drivable_map).
    map_features: Mapping = dataclasses.field(default_factory=dict, repr=False)


def prepare_scenario(scenario: Mapping, *, source: str = "scenario",
                     lane_types: tuple[str, ...] = DRIVABLE_LANE_TYPES) -> PreparedScenario:
    """Normalise (if needed) and stack a scenario once; reuse it for all its samples.

    lane_types: map feature types used as lanes (map lanes, route, paths); bike lanes are left
    out by default (not drivable, and nuPlan's lane layers have none).
    """
    sd = normalise_scenario(scenario, source=source)
    meta = sd["metadata"]
    sdc = meta.get("sdc_id")
    current = meta.get("current_time_index")
    return PreparedScenario(
        source=source, scenario_id=str(sd.get("id", meta.get("scenario_id", ""))),
        steps=sd["length"], sdc_id=None if sdc is None else str(sdc),
        current_index=None if current is None else int(current),
        tracks=stack_tracks(sd["tracks"], sd["length"], time_step(meta)),
        lanes=stack_lanes(sd, lane_types, ignore_speed_limits=meta.get("dataset") == "nuscenes"),
        crosswalks=[f["polygon"] for f in sd["map_features"].values()
                    if f["type"] == CROSSWALK_TYPE],
        map_features=sd["map_features"])


# ---------------------------------------------------------------------------- windows


def sample_windows(prep: PreparedScenario, *, scene_cfg: SceneConfig = SceneConfig(),
                   ego_id: str | None = None, start_index: int | None = None,
                   all_vehicles: bool = False, stride: int = 10,
                   min_future_steps: int | None = None) -> tuple[list[Window], str]:
    """Which (ego, t0) samples a scenario gives, and why none when the list is empty.

    t0: `start_index` when given, else every `stride` steps from `current_time_index`
    (Waymo) or the first step with a full history (H - 1), up to the last step that still has
    `min_future_steps` (default: all future_steps) recorded steps after it.
    Egos: `ego_id`, else the SDC; with `all_vehicles`, also each vehicle observed at t0 and at
    every future step of the window that moves > 2 m in it. Every ego must be observed at t0.
    """
    need = scene_cfg.future_steps if min_future_steps is None else int(min_future_steps)
    if start_index is not None:
        times = [int(start_index)] if 0 <= start_index < prep.steps - need else []
    else:
        first = prep.current_index if prep.current_index is not None else \
            scene_cfg.history_steps - 1
        times = list(range(first, prep.steps - need, max(int(stride), 1)))
    if not times:
        return [], (f"no current step with {need} future steps: the log has {prep.steps} steps"
                    + (f", start_index={start_index}" if start_index is not None else ""))
    tracks = prep.tracks
    index = {tid: k for k, tid in enumerate(tracks.ids)}
    named = ego_id if ego_id is not None else prep.sdc_id
    if ego_id is not None and ego_id not in index:
        raise KeyError(f"{prep.source}: ego_id {ego_id!r} is not a track of this scenario")
    windows = []
    for t0 in times:
        egos = [named] if named in index and tracks.valid[index[named], t0] else []
        if all_vehicles:
            egos += [tid for tid in _moving_vehicles(tracks, t0, scene_cfg.future_steps)
                     if tid not in egos]
        windows += [Window(tid, t0) for tid in egos]
    if windows:
        return windows, ""
    movers = "; no vehicle observed through a window moves > 2 m" if all_vehicles else ""
    if named is None:
        return [], "no sdc_id in the metadata" + (movers or " (pass ego_id or all_vehicles=True)")
    return [], f"ego {named!r} not observed at any current step {times}{movers}"


def _moving_vehicles(tracks: Tracks, t0: int, future_steps: int) -> list[str]:
    end = t0 + future_steps + 1
    if end > tracks.valid.shape[1]:
        return []
    window = slice(t0, end)
    observed = np.all(tracks.valid[:, window], axis=1) & (tracks.kinds == 0)
    travel = np.linalg.norm(tracks.xy[:, window] - tracks.xy[:, t0:t0 + 1], axis=-1).max(axis=1)
    return [tracks.ids[k] for k in np.flatnonzero(observed & (travel > MIN_MOTION_M))]


# ------------------------------------------------------------------------------ cutting


def scenario_samples(scenario: Mapping | PreparedScenario, *, ego_id: str | None = None,
                     start_index: int | None = None, scene_cfg: SceneConfig = SceneConfig(),
                     planner_cfg: PlannerConfig = PlannerConfig(), all_vehicles: bool = False,
                     stride: int = 10, stride_s: float | None = None,
                     min_future_steps: int | None = None, build_paths: bool = True,
                     rear_axle_offset_m: float = REAR_AXLE_OFFSET_M,
                     source: str = "scenario") -> list[Sample]:
    """Cut validated Samples from one scenario (see the module docstring for every rule).

    Args: see `sample_windows` for ego_id, start_index, all_vehicles, stride (steps) and
      min_future_steps; stride_s: the stride in seconds instead (wins when given);
      build_paths: build reference paths (else all paths invalid).
    Returns: list of Samples, shapes from scene_cfg (ego frame at t0, float32).
    """
    prep = scenario if isinstance(scenario, PreparedScenario) else prepare_scenario(
        scenario, source=source)
    windows, _ = sample_windows(prep, scene_cfg=scene_cfg, ego_id=ego_id,
                                start_index=start_index, all_vehicles=all_vehicles,
                                stride=_stride_steps(stride, stride_s, scene_cfg),
                                min_future_steps=min_future_steps)
    return [cut_sample(prep, w, scene_cfg=scene_cfg, planner_cfg=planner_cfg,
                       build_paths=build_paths, rear_axle_offset_m=rear_axle_offset_m)
            for w in windows]


def _stride_steps(stride: int, stride_s: float | None, cfg: SceneConfig) -> int:
    if stride_s is None:
        return int(stride)
    if not stride_s > 0:
        raise ValueError(f"stride_s must be > 0 seconds, got {stride_s}")
    return max(int(round(stride_s / cfg.dt)), 1)


def cut_sample(prep: PreparedScenario, window: Window, *, scene_cfg: SceneConfig = SceneConfig(),
               planner_cfg: PlannerConfig = PlannerConfig(), build_paths: bool = True,
               rear_axle_offset_m: float = REAR_AXLE_OFFSET_M) -> Sample:
    """One Sample for `window` (ego track, t0), validated against scene_cfg."""
    tracks, t0 = prep.tracks, window.t0
    ego = tracks.ids.index(window.ego_id)
    if not tracks.valid[ego, t0]:
        raise ValueError(f"{prep.source}: ego {window.ego_id!r} is not observed at step {t0}")
    rear = rear_axle(tracks.xy[ego], tracks.heading[ego], rear_axle_offset_m)  # (T, 2)
    frame = EgoFrame(origin=rear[t0], yaw=float(tracks.heading[ego, t0]))
    hist = np.arange(t0 - scene_cfg.history_steps + 1, t0 + 1)
    fut = np.arange(t0 + 1, t0 + 1 + scene_cfg.future_steps)
    agents = nearest_agents(tracks, ego, t0, frame, scene_cfg.num_agents)
    agents_past, agents_past_valid = agent_history(tracks, agents, hist, frame, scene_cfg)
    agents_future, agents_future_valid = future_poses(tracks.xy, tracks.heading, tracks.valid,
                                                      agents, fut, frame)
    ego_future, ego_future_valid = future_poses(rear[None], tracks.heading[ego][None],
                                                tracks.valid[ego][None], np.zeros(1, int), fut, frame)
    route = route_lanes(prep.lanes, tracks, ego, t0, fut)
    local = LocalLanes.of(prep.lanes, frame)
    lanes, lanes_valid = lane_features(local, t0, scene_cfg.num_lanes, scene_cfg.lane_points)
    route_feat, route_valid = lane_features(local, t0, scene_cfg.num_route_lanes,
                                            scene_cfg.route_points, subset=route)
    crosswalks, crosswalks_valid = crosswalk_features(prep.crosswalks, frame, scene_cfg)
    limit = prep.lanes.speed_limit[route[0]] if route else np.nan
    scene = Scene(
        ego_past=ego_history(tracks, ego, rear, hist, frame),
        agents_past=agents_past, agents_past_valid=agents_past_valid,
        agents_valid=np.arange(scene_cfg.num_agents) < len(agents),
        lanes=lanes, lanes_valid=lanes_valid,
        crosswalks=crosswalks, crosswalks_valid=crosswalks_valid,
        route_lanes=route_feat[..., :3], route_lanes_valid=route_valid,
        paths=np.zeros((scene_cfg.num_paths, scene_cfg.path_samples, 4), np.float32),
        paths_valid=np.zeros((scene_cfg.num_paths, scene_cfg.path_samples), bool),
        speed_limit=np.float32(limit if np.isfinite(limit) else planner_cfg.default_speed_limit))
    if build_paths:
        scene = with_paths(scene, local, tracks, ego, t0, route, frame, scene_cfg,
                           planner_cfg)
    truth = GroundTruth(ego_future=ego_future[0], ego_future_valid=ego_future_valid[0],
                        agents_future=pad_rows(agents_future, scene_cfg.num_agents),
                        agents_future_valid=pad_rows(agents_future_valid, scene_cfg.num_agents))
    return Sample(scene=scene, truth=truth).validate(
        scene_cfg, source=f"{prep.source} (ego {window.ego_id}, t0={t0})")


# --------------------------------------------------------------------------- directory


@dataclasses.dataclass
class ScenarioNetReport:
    """What a directory read produced.

    kept: files that gave samples; empty: (file, reason) for readable files without a sample
    window; skipped: (file, reason) for unreadable / unsafe / malformed files;
    samples: (file, ego id, t0) per sample, in order; seconds: wall clock of the read.
    """

    kept: int = 0
    empty: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    skipped: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    samples: list[tuple[str, str, int]] = dataclasses.field(default_factory=list)
    seconds: float = 0.0

    def summary(self) -> str:
        lines = [f"{len(self.samples)} sample(s) from {self.kept} file(s); "
                 f"{len(self.empty)} without samples, {len(self.skipped)} skipped; "
                 f"{self.seconds:.1f} s"]
        lines += [f"  no samples {name}: {reason}" for name, reason in self.empty]
        lines += [f"  skipped {name}: {reason}" for name, reason in self.skipped]
        return "\n".join(lines)


def load_scenarionet_dir(directory: str | os.PathLike, *, scene_cfg: SceneConfig = SceneConfig(),
                         planner_cfg: PlannerConfig = PlannerConfig(),
                         all_vehicles: bool = False, stride: int = 10,
                         stride_s: float | None = None, min_future_steps: int | None = None,
                         build_paths: bool = True, verbose: bool = False
                         ) -> tuple[list[Sample], ScenarioNetReport]:
    """Samples of every `*.pkl` under `directory` (recursively, sorted).

    A file that is unsafe, unreadable or breaks the layout (or gives a sample that fails
    Sample.validate) is skipped and reported with its reason; the other arguments are those
    of `scenario_samples`.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: not a directory of ScenarioNet .pkl files")
    began = time.perf_counter()
    samples: list[Sample] = []
    report = ScenarioNetReport()
    for file in sorted(directory.rglob("*.pkl")):
        try:
            prep = prepare_scenario(load_scenario(file), source=str(file))
            windows, reason = sample_windows(
                prep, scene_cfg=scene_cfg, all_vehicles=all_vehicles,
                stride=_stride_steps(stride, stride_s, scene_cfg),
                min_future_steps=min_future_steps)
            cut = [cut_sample(prep, w, scene_cfg=scene_cfg, planner_cfg=planner_cfg,
                              build_paths=build_paths) for w in windows]
        except ValueError as err:  # format, unsafe and corrupt pickle errors, failed validation
            report.skipped.append((str(file), str(err)))
            continue
        except (TypeError, KeyError, IndexError, AttributeError) as err:
            # Untrusted content of an unexpected kind deep inside (e.g. a number for a list).
            report.skipped.append((str(file), f"unexpected content ({type(err).__name__}: "
                                              f"{err})"))
            continue
        if not cut:
            report.empty.append((str(file), reason))
            continue
        samples += cut
        report.kept += 1
        report.samples += [(str(file), w.ego_id, w.t0) for w in windows]
    report.seconds = time.perf_counter() - began
    if verbose:
        print(report.summary())
    return samples, report

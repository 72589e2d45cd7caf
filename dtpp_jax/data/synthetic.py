"""Synthetic scenes for tests and examples: a straight multi-lane road with vehicles.

Everything a real scene has (history, lanes, agents, route, reference paths, truth) is
generated from a seeded numpy Generator, so tests run without any shared data.
"""
from __future__ import annotations

import numpy as np

from dtpp_jax.config import PlannerConfig, SceneConfig
from dtpp_jax.scene import GroundTruth, Sample, Scene

LANE_WIDTH = 3.5  # m


def _lane_polyline(y: float, length: float, points: int) -> np.ndarray:
    x = np.linspace(-20.0, length - 20.0, points)
    return np.stack([x, np.full_like(x, y), np.zeros_like(x)], axis=-1)


def _constant_velocity(x0: float, y0: float, speed: float, steps: np.ndarray) -> np.ndarray:
    t = steps * 0.1
    return np.stack([x0 + speed * t, np.full_like(t, y0), np.zeros_like(t)], axis=-1)


def synthetic_sample(rng: np.random.Generator, *, scene_cfg: SceneConfig = SceneConfig(),
                     planner_cfg: PlannerConfig = PlannerConfig(), num_lanes: int = 3,
                     num_agents: int = 8, build_paths: bool = True) -> Sample:
    """One synthetic Sample: ego on the middle lane at a random speed, agents on all lanes,
    ground truth = the ego keeps its lane with a gentle random speed change.

    Positions in metres in the ego frame; the ego is at the origin heading +x at t = 0.
    """
    c = scene_cfg
    ego_speed = float(rng.uniform(4.0, 12.0))
    ego_accel = float(rng.uniform(-0.5, 0.5))
    hist = np.arange(-(c.history_steps - 1), 1)
    fut = np.arange(1, c.future_steps + 1)
    ego_past = np.zeros((c.history_steps, 7), np.float32)
    ego_past[:, 0] = ego_speed * hist * 0.1
    ego_past[:, 3] = ego_speed
    t_future = fut * 0.1
    ego_future = np.zeros((c.future_steps, 3), np.float32)
    ego_future[:, 0] = ego_speed * t_future + 0.5 * ego_accel * t_future**2
    ego_future[:, 0] = np.maximum.accumulate(np.maximum(ego_future[:, 0], 0.0))
    ego_past[-1, 5] = ego_accel

    lane_offsets = (np.arange(num_lanes) - num_lanes // 2) * LANE_WIDTH
    lanes = np.zeros((c.num_lanes, c.lane_points, 7), np.float32)
    lanes_valid = np.zeros((c.num_lanes, c.lane_points), bool)
    for i, y in enumerate(lane_offsets[: c.num_lanes]):
        lanes[i, :, :3] = _lane_polyline(y, 100.0, c.lane_points)
        lanes[i, :, 6] = 1.0  # traffic light unknown
        lanes_valid[i] = True
    route = np.zeros((c.num_route_lanes, c.route_points, 3), np.float32)
    route_valid = np.zeros((c.num_route_lanes, c.route_points), bool)
    route[0] = _lane_polyline(0.0, 150.0, c.route_points)
    route_valid[0] = True

    agents_past = np.zeros((c.num_agents, c.history_steps, 11), np.float32)
    agents_future = np.zeros((c.num_agents, c.future_steps, 3), np.float32)
    count = min(num_agents, c.num_agents)
    for a in range(count):
        y = float(rng.choice(lane_offsets))
        x = float(rng.uniform(-30.0, 60.0))
        if abs(y) < 1e-6 and abs(x) < 8.0:
            x += 15.0  # keep clear of the ego
        speed = float(rng.uniform(0.0, 12.0))
        agents_past[a, :, :3] = _constant_velocity(x, y, speed, hist)
        agents_past[a, :, 3] = speed
        agents_past[a, :, 6:9] = (4.5, 1.9, 1.0)
        agents_future[a] = _constant_velocity(x, y, speed, fut)
    agents_valid = np.zeros((c.num_agents,), bool)
    agents_valid[:count] = True
    scene = Scene(
        ego_past=ego_past, agents_past=agents_past,
        agents_past_valid=np.repeat(agents_valid[:, None], c.history_steps, axis=1),
        agents_valid=agents_valid, lanes=lanes, lanes_valid=lanes_valid,
        crosswalks=np.zeros((c.num_crosswalks, c.crosswalk_points, 3), np.float32),
        crosswalks_valid=np.zeros((c.num_crosswalks, c.crosswalk_points), bool),
        route_lanes=route, route_lanes_valid=route_valid,
        paths=np.zeros((c.num_paths, c.path_samples, 4), np.float32),
        paths_valid=np.zeros((c.num_paths, c.path_samples), bool),
        speed_limit=np.float32(planner_cfg.default_speed_limit),
    )
    if build_paths:
        from dtpp_jax.data.paths import build_reference_paths

        ref = build_reference_paths(scene, scene_cfg=c, planner_cfg=planner_cfg)
        scene = scene.replace(paths=ref.paths, paths_valid=ref.valid)
    truth = GroundTruth(
        ego_future=ego_future, ego_future_valid=np.ones((c.future_steps,), bool),
        agents_future=agents_future,
        agents_future_valid=np.repeat(agents_valid[:, None], c.future_steps, axis=1),
    )
    return Sample(scene=scene, truth=truth).validate(c, source="synthetic")


def synthetic_batch(seed: int, batch: int, **kwargs) -> list[Sample]:
    """`batch` independent synthetic samples from one seed."""
    rng = np.random.default_rng(seed)
    return [synthetic_sample(rng, **kwargs) for _ in range(batch)]

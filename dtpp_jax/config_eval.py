"""Frozen configuration of the evaluation: nuPlan's open-loop score and the rule-based
baselines (the bottom floor: dtpp_jax.config.Config holds them as `open_loop` and
`baselines`). Hashable (usable as jit static arguments).
"""
from __future__ import annotations

import dataclasses

from dtpp_jax.config_sim import IDMConfig, SimConfig


@dataclasses.dataclass(frozen=True, kw_only=True)
class OpenLoopConfig:
    """Horizons (s), thresholds and weights of nuPlan's open-loop score."""

    dt: float = 0.1
    horizons: tuple[float, ...] = (3.0, 5.0, 8.0)
    thresholds: tuple[float, float, float, float] = (8.0, 8.0, 0.8, 0.8)  # ADE, FDE, AHE, FHE
    weights: tuple[float, float, float, float] = (1.0, 1.0, 2.0, 2.0)
    miss_thresholds: tuple[float, ...] = (6.0, 8.0, 16.0)  # m, one per horizon
    max_miss_rate: float = 0.3
    prediction_horizons: tuple[float, ...] = (3.0, 8.0)

    def horizon_steps(self, horizons=None) -> tuple[int, ...]:
        """Horizons (s; the score's by default) as step counts at `dt`."""
        return tuple(int(round(h / self.dt)) for h in (self.horizons if horizons is None else horizons))


@dataclasses.dataclass(frozen=True, kw_only=True)
class BaselineConfig:
    """Knobs of the rule-based baselines (IDM and PDM-Closed-style). Metres, seconds, m/s."""

    # nuPlan's IDM constants; the ego may brake up to 5 m/s^2 (PlannerConfig.accel_range),
    # harder than the reactive agents' -2 clip, so that it can stop for what it sees late.
    idm: IDMConfig = IDMConfig(accel_range=(-5.0, 1.0))
    # Tracker, bicycle, vehicle box and metric thresholds of the proposal simulation: the
    # closed-loop simulator's own (PDM-Closed simulates proposals as the simulator does).
    sim: SimConfig = SimConfig()
    lane_half_width: float = 1.75  # leader corridor; lane strips of the proposals' metrics
    # Offsets (m, + left): the centreline first so that ties keep the lane.
    lateral_offsets: tuple[float, ...] = (0.0, -1.0, 1.0)
    speed_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)  # x speed limit
    blend_time: float = 3.0  # s of the current speed over which an offset is blended in
    min_blend_length: float = 10.0  # m
    score_steps: int = 40  # 4 s at 0.1 s: the proposals' simulated and scored horizon
    # PDM-Closed's weighted metrics: progress, time to collision, comfort (nuPlan's 5, 5, 2).
    score_weights: tuple[float, float, float] = (5.0, 5.0, 2.0)
    # Route centreline: a path sample is on the route within this distance (m) of a route
    # lane segment running within route_match_heading (rad) of the path; checked every
    # route_check_stride samples over the first route_check_length m.
    route_match_distance: float = 1.0
    route_match_heading: float = 0.5
    route_check_length: float = 60.0
    route_check_stride: int = 10
    # The planner's first path is kept unless another covers more than this fraction more
    # (route lanes include the expert's recorded neighbours: parallel paths tie).
    route_margin: float = 0.25
    # Red lights: the start of a red-lit lane the centreline runs along (matched as the
    # route above), within this many metres, is a stop line for the ego's IDM.
    stop_line_lookahead: float = 80.0
    # The proposals' metrics see the metric_lanes scene lanes nearest the first
    # metric_lookahead m of the centreline (4 s at 15 m/s is 60 m; the map queries cost in
    # proportion to the lanes).
    metric_lanes: int = 12
    metric_lookahead: float = 80.0
    # ... and the first route_strip_length m of the centreline itself as lanes, so that a
    # proposal driving past the scene's lanes along the route is on the drivable area.
    route_strip_length: float = 150.0

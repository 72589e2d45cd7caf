"""driving_direction_compliance: no sustained driving against the lane direction.

As nuPlan, on the ego's box centre:
- the current lane is sticky: kept while the centre stays in it, else the nearest lane that
  contains the centre (none when in no lane);
- per-step progress is the change of the centre's arc length along the current lane; it is
  0 at the first step, at a step in no lane (the lane and the last arc length are kept
  across such steps), and at the first two steps in a newly entered lane;
- at every step k the window sum of increments max(0, k - 10) .. k (11 increments, 1.1 s;
  the shorter windows at the start count too); m = max(0, -min window sum).
Score 1 if m < 2 m, 0.5 if m < 6 m, else 0.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from dtpp_jax.sim import bicycle
from dtpp_jax.sim.metrics import map_queries
from dtpp_jax.sim.metrics.containers import MetricResult, Rollout
from dtpp_jax.config_sim import SimConfig

NO_LANE = -1


def sticky_lanes(inside, distance):
    """(T,) int32 current lane per step (NO_LANE outside every lane).

    inside (T, L) bool: the point is in the lane; distance (T, L) m to the lane centreline.
    """
    def step(previous, row):
        inside_now, distance_now = row
        keep = (previous >= 0) & inside_now[jnp.maximum(previous, 0)]
        nearest = jnp.argmin(jnp.where(inside_now, distance_now, jnp.inf)).astype(jnp.int32)
        lane = jnp.where(keep, previous, jnp.where(jnp.any(inside_now), nearest, NO_LANE))
        return lane, lane

    _, lanes = jax.lax.scan(step, jnp.int32(NO_LANE), (inside, distance))
    return lanes


def lane_progress(rollout: Rollout, *, cfg: SimConfig = SimConfig()):
    """(T,) m: per-step progress of the ego centre along its current lane (module docstring)."""
    centres = bicycle.rear_axle_to_center_box(rollout.ego[:, :3], cfg=cfg.vehicle)[:, :2]
    lanes = map_queries.lane_projections(centres, rollout.map)  # (T, L) each
    current = sticky_lanes(lanes["inside"], lanes["distance"])
    arc = jnp.take_along_axis(lanes["s"], jnp.maximum(current, 0)[:, None], axis=-1)[:, 0]

    def step(carry, row):
        previous_lane, previous_arc, has_previous = carry
        lane, s = row
        off_lane = lane == NO_LANE
        same = lane == previous_lane
        increment = jnp.where(~off_lane & same & has_previous, s - previous_arc, 0.0)
        carry = (jnp.where(off_lane, previous_lane, lane),
                 jnp.where(off_lane | ~same, previous_arc, s),
                 jnp.where(off_lane, has_previous, same))
        return carry, increment

    start = (current[0], jnp.float32(0.0), jnp.array(False))
    _, increments = jax.lax.scan(step, start, (current, arc.astype(jnp.float32)))
    return increments


def worst_window_regress(rollout: Rollout, *, cfg: SimConfig = SimConfig()):
    """() m: the largest backwards progress summed over any window of up to
    `direction_window_steps` increments ending at a step."""
    window = cfg.metrics.direction_window_steps
    cumulative = jnp.cumsum(lane_progress(rollout, cfg=cfg))
    before = jnp.concatenate([jnp.zeros((window,), cumulative.dtype), cumulative])[:-window]
    return jnp.maximum(0.0, -jnp.min(cumulative - before))


def driving_direction_compliance(rollout: Rollout, *, cfg: SimConfig = SimConfig()) -> MetricResult:
    """1, 0.5 or 0 by the worst 1.1 s backwards progress (module docstring). Always valid."""
    regress = worst_window_regress(rollout, cfg=cfg)
    low, high = cfg.metrics.direction_thresholds
    value = jnp.where(regress < low, 1.0, jnp.where(regress < high, 0.5, 0.0))
    return MetricResult(value=value, valid=jnp.array(True))

"""The one planner signature: (params, PlannerInput, key) -> PlannerResult.

Its home is the planner floor so that both the closed-loop simulator (sim/) and the
evaluators and planners (eval/) use it without an upward import.
"""
from __future__ import annotations

from typing import Any, Callable

import jax
from flax import struct

from dtpp_jax.scene import Scene


@struct.dataclass
class PlannerInput:
    """One scene to plan. scene: Scene in the ego frame at t = 0 (rear axle origin, heading 0);
    expert: (80, 3) logged ego future x, y, heading (ego frame; used by log replay only);
    expert_valid: (80,) bool; previous_plan: (80, 3) the last step's plan in this ego frame
    (closed loop; None open loop); previous_valid: () bool, None with it."""

    scene: Scene
    expert: Any
    expert_valid: Any
    previous_plan: Any = None
    previous_valid: Any = None


@struct.dataclass
class PlannerResult:
    """plan: (80, 3) x, y, heading at t = 0.1 .. 8.0 s (rear axle, ego frame, m / rad);
    valid: () bool, the planner produced a real plan (False: a fallback was used)."""

    plan: Any
    valid: Any


PlannerFn = Callable[[Any, PlannerInput, jax.Array], PlannerResult]

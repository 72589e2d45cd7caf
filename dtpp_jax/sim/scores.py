"""nuPlan's aggregate closed-loop score (the same formula for CL-NR and CL-R).

score = prod(multiplier metrics) x sum(w_i m_i) / sum(w_i) over the valid weighted metrics,
multipliers: no_ego_at_fault_collisions, drivable_area_compliance,
driving_direction_compliance, ego_is_making_progress (an invalid one counts as 1);
weighted: ego_progress_along_expert_route 5, time_to_collision_within_bound 5,
speed_limit_compliance 4, ego_is_comfortable 2.
"""
from __future__ import annotations

import jax.numpy as jnp

from dtpp_jax.sim.metrics import METRICS, MetricResult, Rollout, evaluate_metrics
from dtpp_jax.config_sim import SimConfig

MULTIPLIER_METRICS = ("no_ego_at_fault_collisions", "drivable_area_compliance",
                      "driving_direction_compliance", "ego_is_making_progress")
WEIGHTED_METRICS = ("ego_progress_along_expert_route", "time_to_collision_within_bound",
                    "speed_limit_compliance", "ego_is_comfortable")


def closed_loop_score(results: dict[str, MetricResult], *, cfg: SimConfig = SimConfig()):
    """() score in [0, 1] from metric results (values (...), any equal batch shape).

    Raises KeyError naming a missing metric. With no valid weighted metric the score is 0.
    """
    missing = [n for n in MULTIPLIER_METRICS + WEIGHTED_METRICS if n not in results]
    if missing:
        raise KeyError(f"closed_loop_score: results lack {missing}; have {sorted(results)}")
    multiplier = 1.0
    for name in MULTIPLIER_METRICS:
        multiplier = multiplier * jnp.where(results[name].valid, results[name].value, 1.0)
    total, weight_sum = 0.0, 0.0
    for name, weight in zip(WEIGHTED_METRICS, cfg.metrics.score_weights):
        used = results[name].valid
        total = total + jnp.where(used, weight * results[name].value, 0.0)
        weight_sum = weight_sum + jnp.where(used, weight, 0.0)
    return multiplier * jnp.where(weight_sum > 0, total / jnp.maximum(weight_sum, 1e-9), 0.0)


def score_rollout(rollout: Rollout, *, cfg: SimConfig = SimConfig()):
    """All metrics and the aggregate score of one rollout -> ({name: MetricResult}, ())."""
    results = evaluate_metrics(rollout, cfg=cfg, names=tuple(METRICS))
    return results, closed_loop_score(results, cfg=cfg)

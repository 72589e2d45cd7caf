"""Batched open-loop evaluation of any planner on Samples (ego follows the log).

Per sample: planner ADE / FDE / heading errors at 3 s and 8 s. Per scene: the open-loop score over the scene's
frames (one sample per frame; samples cut every 1 s give nuPlan's frame rate).
"""
from __future__ import annotations

from typing import Any

import jax
import numpy as np

from dtpp_jax.config_eval import OpenLoopConfig
from dtpp_jax.eval import open_loop
from dtpp_jax.planner.interface import PlannerInput
from dtpp_jax.scene import Sample


def planner_inputs(batch: Sample) -> PlannerInput:
    """PlannerInput for a batch of Samples (the expert is the recorded ego future)."""
    return PlannerInput(scene=batch.scene, expert=batch.truth.ego_future,
                        expert_valid=batch.truth.ego_future_valid)


def sample_metrics(planner_fn, params, batch: Sample, key: jax.Array) -> dict:
    """Open-loop metrics of one batch (leading axis B); jit this function.

    Returns a dict of (B,) arrays plan_{ade,fde,ahe,fhe}_{3s,8s} (m / rad) with their
    *_count masks, plan_valid, and "plan": (B, 80, 3) for the per-scene score.
    """
    size = batch.scene.ego_past.shape[0]
    keys = jax.random.split(key, size)
    inputs = planner_inputs(batch)
    result = jax.vmap(planner_fn, in_axes=(None, 0, 0))(params, inputs, keys)
    expert, expert_valid = batch.truth.ego_future, batch.truth.ego_future_valid
    out: dict[str, Any] = {"plan_valid": result.valid, "plan": result.plan}
    for steps, tag in ((30, "3s"), (80, "8s")):
        errors = jax.vmap(lambda p, e, v: open_loop.planner_errors(p, e, v, horizon_steps=steps))(
            result.plan, expert, expert_valid)
        for name, summary in errors.items():
            out[f"plan_{name}_{tag}"] = summary.value
            out[f"plan_{name}_{tag}_count"] = summary.count
    return out


def scene_score(plans, experts, expert_valid, frame_valid, *,
                cfg: OpenLoopConfig = OpenLoopConfig()) -> jax.Array:
    """() f32 nuPlan open-loop score of one scene's frames; jit this function.

    plans, experts: (F, 80, 3) m / rad; expert_valid: (F, 80) bool; frame_valid: (F,) bool.
    """
    return open_loop.open_loop_score(plans, experts, expert_valid, frame_valid, cfg=cfg).score


def scene_scores(score_fn, plans: np.ndarray, experts: np.ndarray, expert_valid: np.ndarray,
                 scene_ids: np.ndarray) -> dict[str, float]:
    """nuPlan open-loop score per scene (each sample of a scene is one planning frame).

    score_fn: the jitted scene_score (or any fn of the same signature); plans, experts:
    (N, 80, 3); expert_valid: (N, 80); scene_ids: (N,) strings. Frames are padded to one
    fixed count (a multiple of 16) for every scene, so score_fn compiles once.
    """
    groups = {str(s): np.flatnonzero(scene_ids == s) for s in np.unique(scene_ids)}
    frames = max(len(rows) for rows in groups.values())
    frames = int(16 * np.ceil(frames / 16))
    out = {}
    for scene, rows in groups.items():
        pad = frames - len(rows)
        take = lambda x: np.concatenate([x[rows], np.zeros((pad,) + x.shape[1:], x.dtype)])  # noqa: E731
        frame_valid = np.arange(frames) < len(rows)
        out[scene] = float(score_fn(take(plans), take(experts), take(expert_valid), frame_valid))
    return out

"""Open-loop metrics: nuPlan's open-loop score, planner and prediction ADE / FDE.

nuPlan open-loop score of one scenario (F planning frames, one per second): at horizons
3, 5, 8 s compare the plan with the expert: ADE (mean displacement up to the horizon), FDE
(displacement at it), AHE / FHE (mean / final absolute heading error). Each error is averaged
over valid frames per horizon, then over horizons; score_i = max(0, 1 - e_i / thr_i) with
thresholds 8 m, 8 m, 0.8 rad, 0.8 rad and weights 1, 1, 2, 2. Multiplier: 0 if at some
horizon more than 30 % of the frames have a maximum displacement above 6 / 8 / 16 m.
Plans and experts are (T, 3) x, y (m), heading (rad) at t = dt .. T dt, aligned in time.
Pure functions; vmap over scenarios, the caller jits. Settings: config_eval.OpenLoopConfig.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from dtpp_jax.config_eval import OpenLoopConfig
from dtpp_jax.masked import masked_mean

ERROR_NAMES = ("ade", "fde", "ahe", "fhe")


@struct.dataclass
class MaskedMean:
    """A mean over masked terms: value () (0 when count == 0) and count () of terms.

    Batch means weight by count: sum(value * count) / sum(count) (see `pooled`).
    """

    value: jnp.ndarray
    count: jnp.ndarray


@struct.dataclass
class OpenLoopResult:
    """One scenario: score (), errors {ade, fde, ahe, fhe} () each (m / rad, averaged over
    horizons), miss_rate (H,), valid () (at least one valid frame and horizon)."""

    score: jnp.ndarray
    errors: dict
    miss_rate: jnp.ndarray
    valid: jnp.ndarray


def _masked_mean(values, mask):
    return MaskedMean(value=masked_mean(values, mask), count=jnp.sum(mask))


def pooled(summary: MaskedMean):
    """Mean over a batch of MaskedMean (values (B,), counts (B,)) -> ()."""
    return jnp.sum(summary.value * summary.count) / jnp.maximum(jnp.sum(summary.count), 1)


def _check_length(name, array, steps):
    if array.shape[-2] < steps:
        raise ValueError(f"open_loop: {name} has {array.shape[-2]} steps (shape {array.shape}), "
                         f"expected at least {steps} for the longest horizon")


def frame_errors(plan, expert, expert_valid, *, cfg: OpenLoopConfig = OpenLoopConfig()):
    """Per-horizon errors of one plan (T, 3) against the expert (T, 3), mask (T,).

    Returns dict of (H,) arrays: ade, fde (m), ahe, fhe (rad), max_displacement (m), and
    valid (H,) bool (the expert is valid at the horizon step).
    """
    steps = cfg.horizon_steps()
    _check_length("plan", plan, max(steps))
    _check_length("expert", expert, max(steps))
    displacement = jnp.linalg.norm(plan[:, :2] - expert[:, :2], axis=-1)
    heading = jnp.abs(jnp.mod(plan[:, 2] - expert[:, 2] + jnp.pi, 2 * jnp.pi) - jnp.pi)
    out = {k: [] for k in ERROR_NAMES + ("max_displacement", "valid")}
    for h in steps:
        within = expert_valid[:h]
        out["ade"].append(_masked_mean(displacement[:h], within).value)
        out["ahe"].append(_masked_mean(heading[:h], within).value)
        out["fde"].append(displacement[h - 1])
        out["fhe"].append(heading[h - 1])
        out["max_displacement"].append(jnp.max(jnp.where(within, displacement[:h], 0.0)))
        out["valid"].append(expert_valid[h - 1])
    return {k: jnp.stack(v) for k, v in out.items()}


def open_loop_score(plans, experts, expert_valid, frame_valid, *,
                    cfg: OpenLoopConfig = OpenLoopConfig()) -> OpenLoopResult:
    """nuPlan open-loop score of one scenario.

    Args: plans, experts (F, T, 3); expert_valid (F, T) bool; frame_valid (F,) bool.
    """
    errors = jax.vmap(lambda p, e, v: frame_errors(p, e, v, cfg=cfg))(plans, experts, expert_valid)
    used = errors["valid"] & frame_valid[:, None]  # (F, H)
    horizon_used = jnp.any(used, axis=0)  # (H,)
    averaged = {}
    for name in ERROR_NAMES:
        per_horizon = jax.vmap(lambda x, m: _masked_mean(x, m).value, in_axes=1)(errors[name], used)
        averaged[name] = _masked_mean(per_horizon, horizon_used).value
    misses = errors["max_displacement"] > jnp.asarray(cfg.miss_thresholds, jnp.float32)[None, :]
    miss_rate = jax.vmap(lambda x, m: _masked_mean(x, m).value, in_axes=1)(misses, used)
    multiplier = jnp.where(jnp.any(miss_rate > cfg.max_miss_rate), 0.0, 1.0)
    partial = [jnp.maximum(0.0, 1.0 - averaged[n] / t) for n, t in zip(ERROR_NAMES, cfg.thresholds)]
    weighted = sum(w * s for w, s in zip(cfg.weights, partial)) / sum(cfg.weights)
    valid = jnp.any(horizon_used)
    return OpenLoopResult(score=jnp.where(valid, multiplier * weighted, 0.0), errors=averaged,
                          miss_rate=miss_rate, valid=valid)


def planner_errors(plan, expert, expert_valid, *, horizon_steps: int) -> dict:
    """Planner ADE / FDE (m) and mean / final heading errors (rad) up to `horizon_steps`.

    plan, expert: (T, 3); expert_valid: (T,). Returns {ade, fde, ahe, fhe}: MaskedMean each
    (FDE counts 1 when the expert is valid at the horizon step, else 0).
    """
    _check_length("plan", plan, horizon_steps)
    displacement = jnp.linalg.norm(plan[:horizon_steps, :2] - expert[:horizon_steps, :2], axis=-1)
    heading = jnp.abs(jnp.mod(plan[:horizon_steps, 2] - expert[:horizon_steps, 2] + jnp.pi,
                              2 * jnp.pi) - jnp.pi)
    mask = expert_valid[:horizon_steps]
    final = jnp.zeros((horizon_steps,), bool).at[-1].set(mask[-1])
    return {"ade": _masked_mean(displacement, mask), "fde": _masked_mean(displacement, final),
            "ahe": _masked_mean(heading, mask), "fhe": _masked_mean(heading, final)}


def prediction_errors(predictions, truth, truth_valid, *,
                      cfg: OpenLoopConfig = OpenLoopConfig()) -> dict:
    """Agent prediction ADE / FDE (m) at each prediction horizon (3 s and 8 s by default).

    predictions, truth: (A, T, >=2) x, y first; truth_valid: (A, T) bool (False for padding
    agents). ADE averages every valid (agent, step) up to the horizon; FDE every agent valid
    at the horizon step. Returns {"ade_3s", "fde_3s", "ade_8s", "fde_8s"}: MaskedMean each.
    """
    out = {}
    displacement = jnp.linalg.norm(predictions[..., :2] - truth[..., :2], axis=-1)  # (A, T)
    for horizon, steps in zip(cfg.prediction_horizons, cfg.horizon_steps(cfg.prediction_horizons)):
        _check_length("predictions", predictions, steps)
        tag = f"{horizon:g}s"
        out[f"ade_{tag}"] = _masked_mean(displacement[:, :steps], truth_valid[:, :steps])
        out[f"fde_{tag}"] = _masked_mean(displacement[:, steps - 1], truth_valid[:, steps - 1])
    return out

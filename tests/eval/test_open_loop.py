"""nuPlan open-loop score and ADE / FDE on hand-made plans (jitted, vmapped over scenarios)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtpp_jax.config_eval import OpenLoopConfig
from dtpp_jax.eval import open_loop

CFG = OpenLoopConfig()
FRAMES, STEPS = 5, 80
_SCORE = jax.jit(jax.vmap(lambda p, e, v, f: open_loop.open_loop_score(p, e, v, f, cfg=CFG)))


def _expert():
    """A curving expert (F, T, 3): 10 m/s with a slow left turn, different per frame."""
    t = (np.arange(STEPS) + 1) * 0.1
    frames = []
    for f in range(FRAMES):
        yaw = 0.02 * (t + f)
        frames.append(np.stack([10.0 * t, 0.1 * (t + f) ** 2, yaw], axis=-1))
    return np.asarray(frames, np.float32)


def _lateral_shift(expert, offset):
    """Shift every pose `offset` m to its left (same headings)."""
    shifted = expert.copy()
    shifted[..., 0] -= offset * np.sin(expert[..., 2])
    shifted[..., 1] += offset * np.cos(expert[..., 2])
    return shifted


def _run(plans_a, plans_b, expert_valid=None, frame_valid=None):
    expert = _expert()
    plans = np.stack([plans_a, plans_b])
    experts = np.stack([expert, expert])
    ev = np.ones((2, FRAMES, STEPS), bool) if expert_valid is None else expert_valid
    fv = np.ones((2, FRAMES), bool) if frame_valid is None else frame_valid
    return _SCORE(jnp.asarray(plans), jnp.asarray(experts), jnp.asarray(ev), jnp.asarray(fv))


def test_perfect_plan_scores_one_and_a_far_off_plan_zero():
    expert = _expert()
    result = _run(expert, _lateral_shift(expert, 20.0))
    np.testing.assert_allclose(result.score, [1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(result.miss_rate[1], [1.0, 1.0, 1.0])
    assert bool(np.all(result.valid))


def test_constant_offset_and_heading_error_by_hand():
    expert = _expert()
    heading_off = expert.copy()
    heading_off[..., 2] += 0.4
    result = _run(_lateral_shift(expert, 2.0), heading_off)
    np.testing.assert_allclose(result.errors["ade"], [2.0, 0.0], atol=1e-4)
    np.testing.assert_allclose(result.errors["fhe"], [0.0, 0.4], atol=1e-5)
    # (1 - 2/8) twice with weight 1, heading scores 1 with weight 2 -> (0.75 + 0.75 + 4) / 6.
    np.testing.assert_allclose(result.score, [(0.75 + 0.75 + 4.0) / 6.0, (1 + 1 + 2 * 0.5 + 2 * 0.5) / 6],
                               rtol=1e-5)


def test_miss_rate_multiplier_above_30_percent_of_frames():
    expert = _expert()
    one_miss, two_misses = expert.copy(), expert.copy()
    one_miss[0] = _lateral_shift(expert[:1], 7.0)[0]  # 7 m > 6 m at 3 s, < 8 m and 16 m
    two_misses[:2] = _lateral_shift(expert[:2], 7.0)
    result = _run(one_miss, two_misses)
    np.testing.assert_allclose(result.miss_rate[:, 0], [0.2, 0.4])
    np.testing.assert_allclose(result.miss_rate[:, 1:], 0.0)
    assert float(result.score[0]) > 0.5 and float(result.score[1]) == 0.0


def test_masks_drop_invalid_frames_and_horizons():
    expert = _expert()
    garbage = expert.copy()
    garbage[2] += 100.0  # an invalid frame must not count
    frame_valid = np.ones((2, FRAMES), bool)
    frame_valid[0, 2] = False
    late_off = _lateral_shift(expert, 4.0)
    late_off[:, :50] = expert[:, :50]  # wrong only after 5 s ...
    expert_valid = np.ones((2, FRAMES, STEPS), bool)
    expert_valid[1, :, 50:] = False  # ... where the expert is unknown
    result = _run(garbage, late_off, expert_valid=expert_valid, frame_valid=frame_valid)
    np.testing.assert_allclose(result.score, [1.0, 1.0], atol=1e-6)
    none_valid = _run(expert, expert, frame_valid=np.zeros((2, FRAMES), bool))
    assert not bool(np.any(none_valid.valid)) and float(np.max(none_valid.score)) == 0.0


def test_planner_errors_with_mask():
    expert = _expert()[0]
    plan = _lateral_shift(expert[None], 1.0)[0]
    plan[20:, 2] += 0.2
    valid = np.ones(STEPS, bool)
    valid[40:] = False
    errors = jax.jit(lambda p, e, v: open_loop.planner_errors(p, e, v, horizon_steps=30))(plan, expert, valid)
    np.testing.assert_allclose([errors["ade"].value, errors["fde"].value], [1.0, 1.0], atol=1e-4)
    np.testing.assert_allclose([errors["ahe"].value, errors["fhe"].value], [0.2 * 10 / 30, 0.2], atol=1e-5)
    late = open_loop.planner_errors(plan, expert, valid, horizon_steps=80)
    assert int(late["fde"].count) == 0 and int(late["ade"].count) == 40


def test_prediction_errors_by_hand_and_batched_pooling():
    truth = np.zeros((3, STEPS, 3), np.float32)
    prediction = truth.copy()
    prediction[0, :, 0] = 1.0  # agent 0 off by 1 m throughout
    prediction[1, :, 1] = np.linspace(0.0, 8.0, STEPS)  # agent 1 drifts
    valid = np.ones((3, STEPS), bool)
    valid[2] = False  # padding agent with a huge error must not count
    prediction[2] = 50.0
    batch = jax.jit(jax.vmap(lambda p, t, v: open_loop.prediction_errors(p, t, v, cfg=CFG)))
    out = batch(np.stack([prediction, truth]), np.stack([truth, truth]), np.stack([valid, valid]))
    drift = np.linspace(0.0, 8.0, STEPS)
    np.testing.assert_allclose(out["ade_3s"].value[0], (30 * 1.0 + drift[:30].sum()) / 60, rtol=1e-5)
    np.testing.assert_allclose(out["fde_8s"].value[0], (1.0 + 8.0) / 2, rtol=1e-5)
    np.testing.assert_allclose(out["ade_8s"].value[1], 0.0)
    np.testing.assert_allclose(open_loop.pooled(out["fde_3s"]), (1.0 + drift[29]) / 4, rtol=1e-5)


def test_short_plans_are_rejected():
    expert = _expert()
    with pytest.raises(ValueError, match="plan has 30 steps"):
        open_loop.open_loop_score(expert[:, :30], expert, np.ones((FRAMES, STEPS), bool),
                                  np.ones(FRAMES, bool))

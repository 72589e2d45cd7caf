"""Cubic speed sampler: properties and parity with the golden reference sampler (README 5.5)."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtpp_jax.config import PlannerConfig
from dtpp_jax.planner import sampler

from planner_helpers import pad_paths

WRAP = PlannerConfig(wrap_negative_index=True)
STAGES = {1: (3.0, 30), 2: (5.0, 50)}


def test_exact_divide_is_ieee_under_jit_and_vmap():
    # XLA turns x / const into x * (1/const); the sampler's indices need true division.
    numer = np.random.default_rng(0).uniform(0, 100, (4, 31)).astype(np.float32)
    expected = numer / np.float32(0.1)
    jitted = jax.jit(jax.vmap(lambda x: sampler.exact_divide(x, 0.1)))
    np.testing.assert_array_equal(np.asarray(jitted(numer)), expected)
    np.testing.assert_array_equal(np.asarray(sampler.exact_divide(numer, 0.1)), expected)


def test_cubic_boundary_conditions_and_derivative():
    rng = np.random.default_rng(1)
    v0, a0, vf = (rng.uniform(lo, hi, 16).astype(np.float32)
                  for lo, hi in ((0, 15), (-3, 3), (0, 15)))
    profile = jax.jit(jax.vmap(lambda *x: sampler.cubic_speed_profile(*x, 5.0, 50)))
    t, v, a = (np.asarray(x) for x in profile(v0, a0, vf))
    assert t.shape == v.shape == a.shape == (16, 51) and v.dtype == np.float32
    np.testing.assert_array_equal(v[:, 0], v0)
    np.testing.assert_array_equal(a[:, 0], a0)
    np.testing.assert_allclose(v[:, -1], vf, atol=2e-5)
    np.testing.assert_allclose(a[:, -1], 0.0, atol=2e-5)
    # a = dv/dt: a cubic's central difference is v' + c3 h^2 exactly.
    c3 = a0 / 25.0 + 2.0 * (v0.astype(np.float64) - vf) / 125.0
    central = (v[:, 2:].astype(np.float64) - v[:, :-2]) / (2 * 0.1) - (c3 * 0.01)[:, None]
    np.testing.assert_allclose(central, a[:, 1:-1], atol=2e-4)


def test_arc_length_is_left_riemann_sum():
    v = np.linspace(2.0, 9.0, 31).astype(np.float32)
    s = np.asarray(jax.jit(lambda v: sampler.arc_length(v, 1.5, 3.0))(v))
    expected = 1.5 + np.concatenate([[0.0], np.cumsum(v[:-1].astype(np.float64) * 0.1)])
    np.testing.assert_allclose(s, expected, atol=1e-5)


def test_negative_index_clamps_by_default_and_wraps_on_request():
    path, valid = pad_paths([np.stack([np.arange(100) * 0.1, np.zeros(100), np.zeros(100),
                                       np.arange(100) * 1.0], axis=-1)], num_paths=1)
    raw = jnp.asarray([-7, -1, 0, 5, 99, 140], jnp.int32)
    clamped = np.asarray(sampler.gather_path(path[0], valid[0], raw))[:, 3]
    wrapped = np.asarray(sampler.gather_path(path[0], valid[0], raw, wrap_negative=True))[:, 3]
    np.testing.assert_array_equal(clamped, [0, 0, 0, 5, 99, 99])
    np.testing.assert_array_equal(wrapped, [93, 99, 0, 5, 99, 99])


@pytest.mark.parametrize("num_valid", [290, 300, 301, 310])
def test_drop_rule_checks_the_last_index_against_the_valid_prefix(num_valid):
    # 10 m/s for 3 s: s_30 = 30 m -> last index 300 (or 299 after float32 rounding).
    path, valid = pad_paths([np.stack([np.arange(num_valid) * 0.1] + [np.zeros(num_valid)] * 3,
                                      axis=-1)], num_paths=1)
    cfg = PlannerConfig()
    profile = jax.jit(lambda p, v: sampler.profile_along_path(p, v, 10.0, 0.0, 10.0, 0.0,
                                                              tf=3.0, num_steps=30, cfg=cfg))(
        path[0], valid[0])
    last = int(profile.raw_index[-1])
    assert last in (299, 300)
    assert bool(profile.returned) == (last <= num_valid - 1)
    traj, ok = jax.jit(lambda p, v: sampler.sample_along_path(p, v, 10.0, 0.0, 10.0, 0.0,
                                                              tf=3.0, num_steps=30, cfg=cfg))(
        path[0], valid[0])
    assert traj.shape == (30, 6) and bool(ok) == bool(profile.returned)
    assert int(profile.index.max()) <= num_valid - 1  # reads stay on the valid prefix


def test_dynamic_limits_only_when_enabled():
    n = 1500
    tight_curve = np.stack([np.arange(n) * 0.1, np.zeros(n), np.zeros(n), np.full(n, 0.2)], -1)
    path, valid = pad_paths([tight_curve], num_paths=1)
    on = dataclasses.replace(PlannerConfig(), dynamic_limits=True)

    def ok(v, cfg):
        return jax.jit(lambda p, pv: sampler.sample_along_path(
            p, pv, v, 0.0, v, 0.0, tf=3.0, num_steps=30, cfg=cfg)[1])(path[0], valid[0])

    default_ok, limited_ok, slow_ok = ok(12.0, PlannerConfig()), ok(12.0, on), ok(3.0, on)
    assert bool(default_ok) and not bool(limited_ok) and bool(slow_ok)  # 0.2 * 144 > 3 m/s^2


def test_bad_path_shapes_raise():
    with pytest.raises(ValueError, match="path has shape"):
        sampler.profile_along_path(jnp.zeros((10, 3)), jnp.ones(10, bool), 1.0, 0.0, 1.0, 0.0,
                                   tf=3.0, num_steps=30, cfg=PlannerConfig())
    with pytest.raises(ValueError, match="path_valid"):
        sampler.profile_along_path(jnp.zeros((10, 4)), jnp.ones(9, bool), 1.0, 0.0, 1.0, 0.0,
                                   tf=3.0, num_steps=30, cfg=PlannerConfig())
    with pytest.raises(ValueError, match="horizon"):
        sampler.num_steps_for(0.0)


def test_target_speeds_match_golden_grids(golden_sampler):
    g = golden_sampler
    cfg = PlannerConfig()
    grid1 = jax.jit(jax.vmap(lambda v: sampler.target_speeds(
        v, 15.0, cfg.first_stage_speed_window, cfg.first_stage_speeds)))(g["case/x0"][:, 3])
    np.testing.assert_array_equal(np.asarray(grid1), g["stage1/v_grid"])
    parent_v = g["stage1/trajs"][:, -1, 3]
    grid2 = jax.jit(jax.vmap(lambda v: sampler.target_speeds(
        v, 15.0, cfg.second_stage_speed_window, cfg.second_stage_speeds)))(parent_v)
    np.testing.assert_array_equal(np.asarray(grid2), g["stage2/v_grid"])


# ---- golden raw calls ----------------------------------------------------------------------

def _raw_stage(g, stage):
    mask = g["raw/stage"] == stage
    n = STAGES[stage][1]
    return mask, n


def test_golden_index_and_gather_from_raw_s_exact(golden_sampler, golden_paths32):
    """Suggested test 1: trunc(raw/s / 0.1) == raw/i; gather == raw/traj[..., x y yaw kappa]."""
    g = golden_sampler
    paths, valid = pad_paths(golden_paths32)
    index_fn = jax.jit(lambda s: sampler.arc_length_to_index(s, spacing=0.1))
    gather = jax.jit(jax.vmap(lambda p, v, i: sampler.gather_path(p, v, i, wrap_negative=True)))
    negative_seen = 0
    for stage in (1, 2):
        mask, n = _raw_stage(g, stage)
        s, ref_i = g["raw/s"][mask][:, : n + 1], g["raw/i"][mask][:, : n + 1]
        np.testing.assert_array_equal(np.asarray(index_fn(s)), ref_i)
        returned = g["raw/returned"][mask]
        pid = g["raw/path_id"][mask][returned]
        rows = np.asarray(gather(paths[pid], valid[pid], ref_i[returned].astype(np.int32)))
        ref = g["raw/traj"][mask][returned][:, : n + 1][..., [0, 1, 2, 5]]
        np.testing.assert_array_equal(rows, ref)
        negative_seen += int((ref_i[returned] < 0).any(axis=1).sum())
    assert negative_seen == 12  # the wrap quirk is exercised (README 5.4)


@pytest.fixture(scope="module")
def own_raw_profiles(golden_sampler, golden_paths32):
    """Our profile for every raw golden call (with the reference's wrap), per stage."""
    g = golden_sampler
    paths, valid = pad_paths(golden_paths32)
    out = {}
    for stage, (tf, n) in STAGES.items():
        mask, _ = _raw_stage(g, stage)
        fn = jax.jit(jax.vmap(lambda p, pv, v0, a0, vf, o, tf=tf, n=n: sampler.profile_along_path(
            p, pv, v0, a0, vf, o, tf=tf, num_steps=n, cfg=WRAP)))
        pid = g["raw/path_id"][mask]
        out[stage] = jax.tree_util.tree_map(np.asarray, fn(
            paths[pid], valid[pid], g["raw/v0"][mask], g["raw/a0"][mask], g["raw/vf"][mask],
            g["raw/offset"][mask]))
    return out


@pytest.mark.parametrize("stage", [1, 2])
def test_golden_profiles_t_v_a_s(golden_sampler, own_raw_profiles, stage):
    """Suggested test 2: t exact, v and a atol 2e-5, s atol 5e-5 (offsets are equal)."""
    g = golden_sampler
    mask, n = _raw_stage(g, stage)
    own = own_raw_profiles[stage]
    returned = g["raw/returned"][mask]
    ref = g["raw/traj"][mask][returned][:, : n + 1]
    np.testing.assert_array_equal(own.t[returned], ref[..., 6])
    np.testing.assert_allclose(own.v[returned], ref[..., 3], atol=2e-5, rtol=0)
    np.testing.assert_allclose(own.a[returned], ref[..., 4], atol=2e-5, rtol=0)
    np.testing.assert_allclose(own.s, g["raw/s"][mask][:, : n + 1], atol=5e-5, rtol=0)


@pytest.mark.parametrize("stage", [1, 2])
def test_golden_index_flips_only_near_integers(golden_sampler, own_raw_profiles,
                                               golden_paths32, stage):
    """Suggested test 3: own index - raw/i in {-1, 0, 1}, non-zero only near integers; own
    rows equal the float32 path at the own index."""
    g = golden_sampler
    mask, n = _raw_stage(g, stage)
    own = own_raw_profiles[stage]
    ref_i, ref_s = g["raw/i"][mask][:, : n + 1], g["raw/s"][mask][:, : n + 1]
    diff = own.raw_index - ref_i
    assert set(np.unique(diff)) <= {-1, 0, 1}
    ratio = ref_s.astype(np.float64) / 0.1
    near_integer = np.abs(ratio - np.round(ratio)) < 1e-3
    assert np.all(near_integer[diff != 0])
    assert np.mean(diff != 0) < 0.01
    pid = g["raw/path_id"][mask]
    for path_id, path in enumerate(golden_paths32):
        rows = own.rows[pid == path_id]
        index = own.index[pid == path_id]
        np.testing.assert_array_equal(rows[..., [0, 1, 2, 5]], path[index])


@pytest.mark.parametrize("stage", [1, 2])
def test_golden_returned_exact(golden_sampler, own_raw_profiles, stage):
    """Suggested test 4 (drop decisions); kept / n are checked in the dedup and stage tests."""
    mask, _ = _raw_stage(golden_sampler, stage)
    np.testing.assert_array_equal(own_raw_profiles[stage].returned,
                                  golden_sampler["raw/returned"][mask])

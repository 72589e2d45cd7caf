"""The XLA:CPU compiler-option presets (train.xla_options; evaluation and the benchmarks
compile with them) change speed, not results: plan() compiled under every preset plans as
the default compilation does, and each preset really reaches the compiler (its program
differs from the default's). The data-parallel options: one intra-op thread per device only
when a CPU step is sharded, and the CPU split refused once JAX has started."""
import functools

import jax
import numpy as np
import pytest

import configs
from dtpp_jax import model
from dtpp_jax.data.synthetic import synthetic_sample
from dtpp_jax.planner.plan import plan
from train.xla_options import (COMPILER_OPTIONS, EVALUATION_PRESET, compiler_options,
                                data_parallel_options, set_cpu_devices)

CFG = configs.load("tiny")


@pytest.fixture(scope="module")
def inputs():
    params = model.init_params(jax.random.PRNGKey(0), CFG)
    scene = synthetic_sample(np.random.default_rng(3), scene_cfg=CFG.scene,
                             planner_cfg=CFG.planner).scene
    return params, scene


def _compiled(options, params, scene):
    return jax.jit(functools.partial(plan, cfg=CFG), compiler_options=options).lower(
        params, scene).compile()


def test_evaluation_preset_exists():
    assert EVALUATION_PRESET in COMPILER_OPTIONS
    with pytest.raises(ValueError, match="unknown compiler options"):
        compiler_options("fastest")


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the presets are XLA:CPU options")
@pytest.mark.parametrize("preset", sorted(set(COMPILER_OPTIONS) - {"default"}))
def test_preset_plans_like_the_default_compilation(preset, inputs):
    params, scene = inputs
    default = _compiled({}, params, scene)
    tuned = _compiled(compiler_options(preset), params, scene)
    assert tuned.as_text() != default.as_text()
    ref, out = (jax.device_get(c(params, scene)) for c in (default, tuned))
    assert int(out.tree.best_first_stage) == int(ref.tree.best_first_stage)
    assert int(out.tree.best_child) == int(ref.tree.best_child)
    np.testing.assert_array_equal(out.tree.kept_index, ref.tree.kept_index)
    np.testing.assert_allclose(out.plan, ref.plan, atol=1e-6)
    valid = np.asarray(ref.tree.second_stage.valid)
    assert valid.any()
    np.testing.assert_allclose(out.tree.second_aux.predictions[valid],
                               ref.tree.second_aux.predictions[valid], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(out.tree.second_scores[valid], ref.tree.second_scores[valid],
                               rtol=1e-4, atol=1e-4)


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA:CPU options")
def test_data_parallel_options_single_thread_per_device_only_when_sharded():
    assert data_parallel_options(1) == {}
    assert data_parallel_options(2) == {"xla_cpu_multi_thread_eigen": False}
    with pytest.raises(ValueError, match="num_devices"):
        data_parallel_options(0)


def test_set_cpu_devices_refuses_bad_counts_and_late_calls():
    with pytest.raises(ValueError, match="--cpu-devices"):
        set_cpu_devices(0)
    set_cpu_devices(1)  # the default: nothing to change, fine at any time
    jax.devices()  # the backend is up now
    with pytest.raises(RuntimeError, match="before backends are initialized"):
        set_cpu_devices(2)

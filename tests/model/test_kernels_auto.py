"""What model.compute_dtype / model.kernels 'auto' resolve to: the CPU-feature rules, the
probe, caching, resolution on the host (also when called while jit traces), configs.load
and the errors for bad names."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import pytest

import configs
from configs import cpu as cpu_preset
from dtpp_jax import config as config_lib
from dtpp_jax.model.kernels import Numerics, auto, numerics_for

X86_AVX2 = """processor\t: 0
model name\t: AMD EPYC 7B13
flags\t\t: fpu sse2 avx avx2 fma
"""
X86_AMX = """model name\t: Intel(R) Xeon(R) Platinum 8481C
flags\t\t: avx2 fma avx512f avx512_bf16 amx_bf16 amx_tile amx_int8
"""
ARM = """processor\t: 0
Features\t: fp asimd sve bf16 i8mm
"""


def _never():
    raise AssertionError("the probe ran although the CPU's features decide")


def test_parse_cpuinfo_reads_model_and_flags():
    amd = auto.parse_cpuinfo(X86_AVX2)
    assert amd.model == "AMD EPYC 7B13"
    assert amd.flags_of_interest() == ["avx2", "fma"]
    assert auto.parse_cpuinfo(X86_AMX).flags_of_interest() == [
        "avx2", "fma", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8"]
    arm = auto.parse_cpuinfo(ARM)
    assert arm.model == "" and "bf16" in arm.flags


@pytest.mark.parametrize("text,backend,speedup,expected,probed", [
    (X86_AMX, "cpu", None, "bfloat16", False),
    (X86_AVX2, "cpu", None, "float32", False),
    (X86_AMX.replace(" amx_bf16 amx_tile amx_int8", ""), "cpu", 1.6, "bfloat16", True),
    (X86_AMX.replace(" amx_bf16 amx_tile amx_int8", ""), "cpu", 1.1, "float32", True),
    (ARM, "cpu", 1.3, "bfloat16", True),
    ("", "cpu", 0.8, "float32", True),
    (X86_AVX2, "gpu", 3.0, "bfloat16", True),
    (X86_AVX2, "gpu", 1.0, "float32", True),
])
def test_compute_dtype_decision(text, backend, speedup, expected, probed):
    calls = []

    def probe():
        calls.append(1)
        return speedup

    dtype, reason = auto.compute_dtype_decision(backend, auto.parse_cpuinfo(text),
                                                probe if probed else _never)
    assert dtype == expected
    assert bool(calls) == probed and reason
    if probed:
        assert f"x{speedup:.2f}" in reason


def test_this_machine_picks_float32_without_bf16_instructions():
    """bf16 matmuls are slower than f32 on a CPU without AMX or AVX512-BF16."""
    flags = auto.cpu_info().flags
    if jax.default_backend() != "cpu" or not flags or flags & {"amx_bf16", "avx512_bf16",
                                                                "bf16"}:
        pytest.skip("the rule under test is for CPUs without bf16 matmul instructions")
    assert auto.resolve_compute_dtype("auto") == "float32"


def test_decisions_are_cached_per_process():
    first = auto.auto_compute_dtype_decision()
    assert auto.auto_compute_dtype_decision() is first
    assert auto.auto_compute_dtype_decision.cache_info().hits >= 1


def test_probe_runs_eagerly_while_jit_traces():
    """The probe returns a Python float even when first called inside a traced function."""
    seen = []

    @jax.jit
    def traced(x):
        seen.append(auto.bf16_matmul_speedup.__wrapped__(size=32, repeats=1))
        return x + 1.0

    traced(jnp.zeros(()))
    assert isinstance(seen[0], float) and seen[0] > 0


def test_kernels_environment_override(monkeypatch):
    for value, expected in (("reference", "reference"), ("xla_cpu", "xla_cpu")):
        monkeypatch.setenv(auto.KERNELS_ENV, value)
        auto.kernels_override.cache_clear()
        assert auto.resolve_kernels("auto", "float32") == expected
        assert auto.resolve_kernels("xla_cpu" if value == "reference" else "reference",
                                    "float32") != expected  # explicit names are kept
    monkeypatch.setenv(auto.KERNELS_ENV, "fast")
    auto.kernels_override.cache_clear()
    with pytest.raises(ValueError, match="DTPP_JAX_KERNELS.*'fast'"):
        auto.resolve_kernels("auto", "float32")
    monkeypatch.undo()
    auto.kernels_override.cache_clear()


def test_kernels_auto_follows_the_measured_table():
    if auto.kernels_override() is not None:
        pytest.skip(f"${auto.KERNELS_ENV} overrides 'auto'")
    for dtype in ("float32", "bfloat16"):
        won = (jax.default_backend(), dtype) in auto.TUNED_KERNELS_WIN
        assert auto.resolve_kernels("auto", dtype) == ("xla_cpu" if won else "reference")
        assert auto.resolve_kernels("reference", dtype) == "reference"
    if jax.default_backend() != "cpu":
        assert auto.resolve_kernels("auto", "float32") == "reference"


def test_configs_load_resolves_auto_and_keeps_explicit_choices():
    raw = cpu_preset.get_config()
    assert (raw.model.compute_dtype, raw.model.kernels) == ("auto", "auto")
    loaded = configs.load("cpu")
    assert loaded.model.compute_dtype == auto.resolve_compute_dtype("auto")
    assert loaded.model.kernels == auto.resolve_kernels("auto", loaded.model.compute_dtype)
    assert "auto" not in (loaded.model.compute_dtype, loaded.model.kernels)
    assert loaded == dataclasses.replace(raw, model=dataclasses.replace(
        raw.model, compute_dtype=loaded.model.compute_dtype, kernels=loaded.model.kernels))
    reference = configs.load("reference")
    assert reference.model.compute_dtype == "float32"  # parity runs in float32
    explicit = config_lib.replace(loaded, **{"model.kernels": "reference"})
    assert auto.resolve_config(explicit) is explicit
    # What a checkpoint records round-trips; an old record without the field reads as 'auto'.
    assert config_lib.from_dict(config_lib.to_dict(loaded)) == loaded
    record = config_lib.to_dict(loaded)
    del record["model"]["kernels"]
    assert config_lib.from_dict(record).model.kernels == "auto"


def test_numerics_for_resolves_and_numerics_rejects_auto():
    numerics = numerics_for(config_lib.ModelConfig(compute_dtype="auto", kernels="auto"))
    assert numerics.compute_dtype in ("float32", "bfloat16")
    assert numerics.ops.name == numerics.kernels
    assert numerics.dtype == jnp.dtype(numerics.compute_dtype)
    with pytest.raises(ValueError, match="compute_dtype.*numerics_for.*'auto'"):
        Numerics(compute_dtype="auto")
    with pytest.raises(ValueError, match="model.kernels.*'xla_gpu'"):
        Numerics(kernels="xla_gpu")


@pytest.mark.parametrize("key,value", [("model.kernels", "fast"),
                                       ("model.compute_dtype", "float16")])
def test_bad_names_are_refused_with_the_key(key, value):
    with pytest.raises(ValueError, match=rf"{key}.*{value!r}"):
        config_lib.replace(configs.load("tiny"), **{key: value})
    with pytest.raises(ValueError, match="model.compute_dtype"):
        auto.resolve_compute_dtype("half")

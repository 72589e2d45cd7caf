"""Resolution of the model's 'auto' settings, on the host, once per process.

compute_dtype 'auto' -> 'bfloat16' only where bfloat16 matmuls are really faster:
  CPU with AMX (amx_bf16)                    -> bfloat16 (its tile unit runs bf16 dots ~2x f32)
  CPU with AVX512-BF16 but no AMX            -> the probe decides
  other x86 CPUs (AVX2, AVX-512 without BF16) -> float32 (no bf16 dot instructions: XLA
                                                converts, and bf16 measured slower)
  CPU without readable flags, or any other backend -> the probe decides
The probe times one jitted square matmul in float32 and in bfloat16 (float32 accumulation)
and picks bfloat16 when it is at least BF16_MIN_SPEEDUP times faster.

kernels 'auto' -> 'xla_cpu' where the tuned set was measured to beat the reference set
(TUNED_KERNELS_WIN: on XLA:CPU, both dtypes), 'reference' everywhere else (the rules were
tuned for XLA:CPU's matmul library; on other backends they were never measured). The
environment variable DTPP_JAX_KERNELS ('reference' or 'xla_cpu') overrides that choice for a
whole process, e.g. to run the test suite through the other set.

Each decision is cached for the life of the process (functools.cache), so every model built
in one process computes the same way. Presets loaded with configs.load are resolved at load,
and the resolved names are what a checkpoint's config records; a config that still says
'auto' is resolved in the same way when the model is built.
"""
from __future__ import annotations

import dataclasses
import functools
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

COMPUTE_DTYPES = ("float32", "bfloat16")
# x86 /proc/cpuinfo flags (and the ARM feature 'bf16') that bear on matmul speed.
FLAGS_OF_INTEREST = ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile",
                     "amx_bf16", "amx_int8", "bf16")
BF16_MIN_SPEEDUP = 1.25
KERNELS_ENV = "DTPP_JAX_KERNELS"
# (backend, compute dtype) pairs where the xla_cpu set beat the reference set (docs/kernels.md).
TUNED_KERNELS_WIN = frozenset({("cpu", "float32"), ("cpu", "bfloat16")})


@dataclasses.dataclass(frozen=True)
class CpuInfo:
    """The host CPU as /proc/cpuinfo names it: model name ('' if unknown) and all its flags."""

    model: str
    flags: frozenset

    def flags_of_interest(self) -> list[str]:
        """The FLAGS_OF_INTEREST this CPU has, in that order."""
        return [flag for flag in FLAGS_OF_INTEREST if flag in self.flags]


def parse_cpuinfo(text: str) -> CpuInfo:
    """CpuInfo from the text of /proc/cpuinfo (x86 'flags' or ARM 'Features' lines)."""
    model, flags = "", set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key == "model name" and not model:
            model = value.strip()
        elif key in ("flags", "features"):
            flags.update(value.split())
    return CpuInfo(model=model, flags=frozenset(flags))


@functools.cache
def cpu_info() -> CpuInfo:
    """This host's CpuInfo (empty where /proc/cpuinfo cannot be read)."""
    try:
        with open("/proc/cpuinfo") as f:
            return parse_cpuinfo(f.read())
    except OSError:
        return CpuInfo(model="", flags=frozenset())


def _min_seconds(fn, *args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))  # compile and warm up
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - start)
    return best


@functools.cache
def bf16_matmul_speedup(size: int = 1024, repeats: int = 5) -> float:
    """float32 time / bfloat16 time of a jitted (size x size) @ (size x size) matmul on the
    default backend (bfloat16 accumulates in float32); best of `repeats` after a warm-up.
    Evaluated eagerly even when called while a jax.jit is tracing."""
    with jax.ensure_compile_time_eval():
        matmul = jax.jit(lambda a, b: jnp.matmul(a, b, preferred_element_type=jnp.float32))
        values = np.random.default_rng(0).standard_normal((size, size)).astype(np.float32)
        seconds = {}
        for dtype in (jnp.float32, jnp.bfloat16):
            a = jnp.asarray(values, dtype)
            seconds[dtype] = _min_seconds(matmul, a, a, repeats=repeats)
    return seconds[jnp.float32] / seconds[jnp.bfloat16]


def compute_dtype_decision(backend: str, cpu: CpuInfo, probe) -> tuple[str, str]:
    """(dtype, reason) for compute_dtype 'auto' on `backend` with `cpu`; probe() -> the
    bf16 speedup, called only when the features do not decide."""
    if backend == "cpu" and "amx_bf16" in cpu.flags:
        return "bfloat16", "CPU has AMX-BF16"
    if backend == "cpu" and cpu.flags and not cpu.flags & {"avx512_bf16", "bf16"}:
        return "float32", "CPU has no bfloat16 matmul instructions (no AMX, no AVX512-BF16)"
    speedup = probe()
    dtype = "bfloat16" if speedup >= BF16_MIN_SPEEDUP else "float32"
    return dtype, f"probe: bfloat16 matmul x{speedup:.2f} the speed of float32 on {backend}"


@functools.cache
def auto_compute_dtype_decision() -> tuple[str, str]:
    """(dtype, reason) that compute_dtype 'auto' resolves to in this process."""
    return compute_dtype_decision(jax.default_backend(), cpu_info(), bf16_matmul_speedup)


def resolve_compute_dtype(name: str) -> str:
    """'float32' or 'bfloat16': `name` itself, or this process's choice for 'auto'."""
    if name == "auto":
        return auto_compute_dtype_decision()[0]
    if name not in COMPUTE_DTYPES:
        raise ValueError(f"model.compute_dtype must be 'auto', 'float32' or 'bfloat16', "
                         f"got {name!r}")
    return name


@functools.cache
def kernels_override() -> str | None:
    """The kernel set named by $DTPP_JAX_KERNELS (read once per process), or None."""
    name = os.environ.get(KERNELS_ENV, "").strip()
    if name and name not in ("reference", "xla_cpu"):
        raise ValueError(f"${KERNELS_ENV}={name!r}: expected 'reference' or 'xla_cpu'")
    return name or None


def resolve_kernels(name: str, compute_dtype: str) -> str:
    """'reference' or 'xla_cpu': `name` itself, or for 'auto' the $DTPP_JAX_KERNELS override
    if set, else the tuned set where it was measured to win on this backend with
    `compute_dtype`."""
    if name != "auto":
        return name
    if kernels_override() is not None:
        return kernels_override()
    won = (jax.default_backend(), resolve_compute_dtype(compute_dtype)) in TUNED_KERNELS_WIN
    return "xla_cpu" if won else "reference"


def resolve_model_config(model_cfg):
    """The ModelConfig with compute_dtype and kernels resolved (no 'auto' left)."""
    dtype = resolve_compute_dtype(model_cfg.compute_dtype)
    kernels = resolve_kernels(model_cfg.kernels, dtype)
    if (dtype, kernels) == (model_cfg.compute_dtype, model_cfg.kernels):
        return model_cfg
    return dataclasses.replace(model_cfg, compute_dtype=dtype, kernels=kernels)


def resolve_config(cfg):
    """The Config with its model section resolved (see resolve_model_config)."""
    model_cfg = resolve_model_config(cfg.model)
    return cfg if model_cfg is cfg.model else dataclasses.replace(cfg, model=model_cfg)


def describe() -> dict:
    """What 'auto' resolves to here and why, with the CPU's model and flags of interest
    (for benchmark records)."""
    dtype, reason = auto_compute_dtype_decision()
    return {"backend": jax.default_backend(), "cpu_model": cpu_info().model,
            "cpu_flags": cpu_info().flags_of_interest(), "compute_dtype": dtype,
            "compute_dtype_reason": reason, "kernels": resolve_kernels("auto", dtype)}


__all__ = ["BF16_MIN_SPEEDUP", "COMPUTE_DTYPES", "CpuInfo", "FLAGS_OF_INTEREST",
           "KERNELS_ENV", "TUNED_KERNELS_WIN", "kernels_override", "auto_compute_dtype_decision",
           "bf16_matmul_speedup",
           "compute_dtype_decision", "cpu_info", "describe", "parse_cpuinfo",
           "resolve_compute_dtype", "resolve_config", "resolve_kernels",
           "resolve_model_config"]

"""Shared benchmark helpers: timing (median over repeats after warm-up), machine facts,
JSON output. Benchmarks are not tests: run them by hand, e.g. `python -m bench.bench_plan`."""
from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp

from dtpp_jax.model.kernels import describe as describe_auto
from train.allocator import loaded_allocator


def block(tree: Any) -> Any:
    return jax.block_until_ready(tree)


def time_call(fn: Callable[[], Any], *, repeats: int = 7, warmup: int = 2) -> dict:
    """Median / min / max wall time (ms) of fn() (outputs blocked on) over `repeats` calls."""
    for _ in range(warmup):
        block(fn())
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        block(fn())
        times.append((time.perf_counter() - start) * 1e3)
    return {"median_ms": statistics.median(times), "min_ms": min(times), "max_ms": max(times),
            "repeats": repeats}


def interleaved(calls: dict[str, Callable[[], Any]], *, rounds: int, repeats: int) -> dict:
    """Time several warm calls in turn: in each of `rounds` rounds every call runs `repeats`
    times (its median kept), so the VM's slow speed drifts reach all calls alike.

    Returns {name: {"median_ms": median of the round medians, "rounds_ms": [...],
    "ratios_to_first": [its round median / the first call's, per round],
    "ratio_to_first": their median}}. The spread of the per-round ratios is the noise to
    judge a ratio by: on the 2-core VM two compilations of the same training step gave a
    median of 0.999 with single rounds up to 7 % apart.
    """
    per_round = {name: [] for name in calls}
    for _ in range(rounds):
        for name, fn in calls.items():
            per_round[name].append(time_call(fn, repeats=repeats, warmup=0)["median_ms"])
    first = per_round[next(iter(calls))] if calls else []
    result = {}
    for name, times in per_round.items():
        ratios = [t / f for t, f in zip(times, first)]
        result[name] = {"median_ms": statistics.median(times), "rounds_ms": times,
                        "ratios_to_first": ratios, "ratio_to_first": statistics.median(ratios)}
    return result


def print_interleaved(timings: dict, decimals: int) -> None:
    """One line per variant of an `interleaved` result: its median (ms), its median ratio to
    the first variant and the range of the per-round ratios."""
    for name, timing in timings.items():
        ratios = timing["ratios_to_first"]
        print(f"interleaved {name}: {timing['median_ms']:.{decimals}f} ms "
              f"(x{timing['ratio_to_first']:.3f} of the first; rounds "
              f"{min(ratios):.3f}-{max(ratios):.3f})", flush=True)


def machine() -> dict:
    """What the numbers were measured on: the CPU model and its flags of interest, what the
    model's 'auto' settings resolve to here (compute dtype and why, kernel set), cores,
    software, devices, load and allocator."""
    auto = describe_auto()
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"cpu": auto["cpu_model"], "cpu_flags": auto["cpu_flags"],
            "auto_compute_dtype": auto["compute_dtype"],
            "auto_compute_dtype_reason": auto["compute_dtype_reason"],
            "auto_kernels": auto["kernels"], "cores": os.cpu_count(),
            "platform": platform.platform(), "python": sys.version.split()[0],
            "jax": jax.__version__, "devices": [str(d) for d in jax.devices()], "loadavg": load,
            "allocator": loaded_allocator()}


def print_machine(facts: dict) -> None:
    """One line to stderr: the CPU, its flags of interest and the dtype 'auto' chose."""
    print(f"cpu: {facts['cpu'] or 'unknown'}; flags: {' '.join(facts['cpu_flags']) or 'none'};"
          f" auto compute dtype: {facts['auto_compute_dtype']} "
          f"({facts['auto_compute_dtype_reason']}); auto kernels: {facts['auto_kernels']}",
          file=sys.stderr, flush=True)


def matmul_peak(dtype=jnp.float32, *, shape=(2048, 2048, 2048), repeats: int = 5) -> dict:
    """Jitted matmul throughput (GFLOP/s) at `shape` (m, k, n); bf16 accumulates in f32."""
    m, k, n = shape
    a = jnp.ones((m, k), dtype)
    b = jnp.ones((k, n), dtype)
    f = jax.jit(lambda x, y: jnp.matmul(x, y, preferred_element_type=jnp.float32))
    timing = time_call(lambda: f(a, b), repeats=repeats)
    return {"dtype": jnp.dtype(dtype).name, "shape": shape,
            "gflops": 2 * m * k * n / (timing["median_ms"] * 1e-3) / 1e9, **timing}


def result_header() -> dict:
    """The start of a benchmark's JSON: the machine (printed to stderr too), its f32/bf16
    matmul peak measured now, and an empty "runs" list."""
    facts = machine()
    print_machine(facts)
    return {"machine": facts, "matmul_peak": [matmul_peak(jnp.float32),
                                              matmul_peak(jnp.bfloat16)], "runs": []}


def config_sweep(config_names: str, dtypes: str, xla_presets: str):
    """Yield (config name, compute dtype, XLA preset, Config) over the comma-separated lists,
    the Config loaded from configs/ with model.compute_dtype set ('auto' allowed: the
    Config holds the resolved dtype)."""
    import configs
    from dtpp_jax.config import replace
    from dtpp_jax.model.kernels import resolve_config

    for name in config_names.split(","):
        for dtype in dtypes.split(","):
            for xla in xla_presets.split(","):
                cfg = replace(configs.load(name), **{"model.compute_dtype": dtype})
                yield name, dtype, xla, resolve_config(cfg)


def emit(result: dict, path: str | None = None) -> None:
    """Print the JSON result (and write it to `path` when given)."""
    text = json.dumps(result, indent=2, default=float)
    print(text)
    if path:
        with open(path, "w") as f:
            f.write(text + "\n")

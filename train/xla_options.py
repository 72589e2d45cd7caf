"""XLA:CPU compiler-option presets for `jax.jit(..., compiler_options=...)`.

Planning and evaluation compile with EVALUATION_PRESET; training with the default (the
planning preset makes the training step 2x slower). Off CPU every preset is {}.
"""
from __future__ import annotations

import jax

# XLA:CPU (jax 0.10) hands dots to YNNPACK and by default also pulls neighbouring
# elementwise ops and reductions (LayerNorm, max-pools, GELU tails) into those fusions; the
# profile shows some of them running several times slower than the dot alone, worst under
# vmap. Optimization barriers are no reliable fence against XLA's own rewrites here (one
# between a transpose and a bf16 dot did not stop XLA folding the transpose into the dot and
# running it in f32), though the cost network's barriers measurably help; the presets change
# the fusion passes instead.
# 'individual_dot' gives YNNPACK only the dots, and turns off XLA's tree-reduction rewrite,
# which (once YNNPACK no longer takes the reductions) splits every reduction over more than
# 32 elements into a reduce-window + reduce: in a bf16 encode the softmax's max and sum over
# 236 keys took ~470 us per layer that way, ~230 us as plain reductions. Measured on the
# 2-core box, in-process A/Bs: bf16 plan() 109 -> 84 ms (YNNPACK dots only), then 45.1 ->
# 40.7 ms (no tree reduction, with cost.mean_over_steps; default preset 48.7 ms); f32 95.0 ->
# 85.0 ms (default 90.9 ms); the training step 2.3x SLOWER, so it is an option for planning,
# not a default.
COMPILER_OPTIONS = {
    "default": {},
    "individual_dot": {"xla_cpu_experimental_ynn_fusion_type":
                       "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT",
                       "xla_disable_hlo_passes": "tree_reduction_rewriter"},
}


def compiler_options(name: str) -> dict:
    """The jax.jit compiler_options preset `name` (see COMPILER_OPTIONS); {} off CPU."""
    if name not in COMPILER_OPTIONS:
        raise ValueError(f"unknown compiler options {name!r}; expected one of "
                         f"{sorted(COMPILER_OPTIONS)}")
    return COMPILER_OPTIONS[name] if jax.default_backend() == "cpu" else {}


# Closed-loop simulation (cpu config, 150 steps, in-process A/B of the default preset against
# this one, identical scores): DTPP 33.7 -> 38.0 scene-steps/s at batch 1 and 38.1 -> 44.2 at
# batch 8, PDM-style 106 -> 144 (batch 1), IDM 561 -> 615 (batch 8).
EVALUATION_PRESET = "individual_dot"


# Data parallelism inside one CPU process: `jax_num_cpu_devices` (train.train --cpu-devices,
# bench.bench_train --devices) splits the host into XLA:CPU devices, and the sharded step then
# runs one batch shard per device. With the intra-op Eigen pool left on, the two shards of the
# 2-core machine compete for both threads and the bf16 reference step did not move (2.84 vs
# 2.91 s, 14 alternating rounds); with each shard on one intra-op thread it took x0.92-0.95
# of the 1-device step (three in-process A/Bs of 8-14 rounds: 2.99 vs 3.21 s, 3.13 vs 3.34 s,
# 3.42 vs 3.62 s; x0.97 in a noisier bench_train run), f32 x0.91-1.01; at the `cpu` size no
# difference. One device with the pool off: x1.01.
def data_parallel_options(num_devices: int) -> dict:
    """jax.jit compiler_options for a step sharded over `num_devices` devices of this process
    (a mesh's local devices; other hosts' do not count): on CPU with more than one, every
    device's shard runs on one intra-op thread ({"xla_cpu_multi_thread_eigen": False});
    otherwise {}."""
    if num_devices < 1:
        raise ValueError(f"num_devices must be >= 1, got {num_devices}")
    if num_devices == 1 or jax.default_backend() != "cpu":
        return {}
    return {"xla_cpu_multi_thread_eigen": False}


def set_cpu_devices(count: int) -> None:
    """Split the host CPU into `count` XLA devices (jax_num_cpu_devices) for data-parallel
    training in one process. Call before any JAX computation; JAX raises RuntimeError after
    its backends are initialised. count 1 leaves the default."""
    if count < 1:
        raise ValueError(f"--cpu-devices must be >= 1, got {count}")
    if count > 1:
        jax.config.update("jax_num_cpu_devices", count)


def add_xla_argument(parser, what: str = "the evaluation") -> None:
    """Add `--xla PRESET` (default EVALUATION_PRESET) to an argparse parser."""
    parser.add_argument("--xla", default=EVALUATION_PRESET, choices=sorted(COMPILER_OPTIONS),
                        help=f"jit compiler-option preset of {what} (train.xla_options)")

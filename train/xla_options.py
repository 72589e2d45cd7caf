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


def add_xla_argument(parser, what: str = "the evaluation") -> None:
    """Add `--xla PRESET` (default EVALUATION_PRESET) to an argparse parser."""
    parser.add_argument("--xla", default=EVALUATION_PRESET, choices=sorted(COMPILER_OPTIONS),
                        help=f"jit compiler-option preset of {what} (train.xla_options)")

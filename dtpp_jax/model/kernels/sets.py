"""The kernel interface: one frozen record of functions per kernel set, looked up by name."""
from __future__ import annotations

import dataclasses
from typing import Callable

from dtpp_jax.model.kernels import reference, xla_cpu


@dataclasses.dataclass(frozen=True)
class Kernels:
    """The functions the model calls for its heavy arithmetic; every set implements all of
    them with the same signatures and results (kernels.reference is the definition).

    dense(x (..., K), weight (K, N), compute_dtype) -> (..., N) float32
    feed_forward(x (..., D), w1 (D, F), b1 (F,), w2 (F, D), b2 (D,), words (2,) uint32,
                 rate, compute_dtype) -> (..., D) float32
    layer_norm(x (..., D), scale (D,), bias (D,)) -> (..., D) float32
    attention_logits(q (B, Q, H, dh), k (B, K, H, dh), compute_dtype) -> (B, H, Q, K)
    attention_mix(probs (B, H, Q, K), values (B, K, H, dh), compute_dtype) -> (B, Q, H, dh)
    dropped_scene_attention(agent_logits (H, A, N), tree_logits (H, M, n, N), values
                 (N, H, dh), scene_valid (N,), branch_valid (M,), words (2,), *, rate,
                 mask_value, compute_dtype) -> (A, M, n, H, dh) float32
    max_pooled_matmul(x (M, A, T, F), kernel (F, I), compute_dtype) -> (M, T, I) float32
    mean_over_steps(x (M, T, I)) -> (M, I)
    """

    name: str
    dense: Callable
    feed_forward: Callable
    layer_norm: Callable
    attention_logits: Callable
    attention_mix: Callable
    dropped_scene_attention: Callable
    max_pooled_matmul: Callable
    mean_over_steps: Callable


def _collect(name: str, module) -> Kernels:
    """The Kernels record of `module`'s functions of the interface's names."""
    fields = [f.name for f in dataclasses.fields(Kernels) if f.name != "name"]
    return Kernels(name=name, **{field: getattr(module, field) for field in fields})


KERNEL_SETS = {"reference": _collect("reference", reference),
               "xla_cpu": _collect("xla_cpu", xla_cpu)}


def kernel_set(name: str) -> Kernels:
    """The kernel set called `name` ('reference' or 'xla_cpu'; 'auto' is resolved first by
    kernels.resolve_kernels)."""
    if name not in KERNEL_SETS:
        raise ValueError(f"model.kernels: unknown kernel set {name!r}; expected one of "
                         f"{sorted(KERNEL_SETS)} (or 'auto', resolved on the host)")
    return KERNEL_SETS[name]


__all__ = ["KERNEL_SETS", "Kernels", "kernel_set"]

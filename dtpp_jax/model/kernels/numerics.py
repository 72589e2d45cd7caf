"""Numerics: how a model module computes (matmul operand dtype and kernel set)."""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from dtpp_jax.model.kernels.auto import COMPUTE_DTYPES, resolve_model_config
from dtpp_jax.model.kernels.sets import Kernels, kernel_set


@dataclasses.dataclass(frozen=True)
class Numerics:
    """The resolved compute dtype ('float32' or 'bfloat16': matmul operands; accumulation,
    softmax and normalisation stay float32) and kernel set ('reference' or 'xla_cpu') that
    the model's modules use. Hashable, so it can be a flax module attribute."""

    compute_dtype: str = "float32"
    kernels: str = "reference"

    def __post_init__(self):
        if self.compute_dtype not in COMPUTE_DTYPES:
            raise ValueError(f"Numerics.compute_dtype must be one of {COMPUTE_DTYPES} "
                             f"(resolve 'auto' with numerics_for), got {self.compute_dtype!r}")
        kernel_set(self.kernels)  # raises for an unknown name

    @property
    def dtype(self):
        """The jnp dtype of matmul operands."""
        return jnp.float32 if self.compute_dtype == "float32" else jnp.bfloat16

    @property
    def ops(self) -> Kernels:
        """The kernel set's functions."""
        return kernel_set(self.kernels)


def numerics_for(model_cfg) -> Numerics:
    """The Numerics of a ModelConfig, its 'auto' settings resolved on the host (cached per
    process, see kernels.auto)."""
    resolved = resolve_model_config(model_cfg)
    return Numerics(compute_dtype=resolved.compute_dtype, kernels=resolved.kernels)


__all__ = ["Numerics", "numerics_for"]

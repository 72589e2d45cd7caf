"""The model's heavy arithmetic behind one interface, in interchangeable kernel sets.

  reference  plain jnp, differentiated by autodiff: the definition of each kernel; every JAX
             transformation works through it (jax.jvp included).
  xla_cpu    the same functions with hand-written reverse rules and operand layouts tuned
             for XLA:CPU (reverse mode only); see docs/kernels.md for why each exists.

The set is chosen by ModelConfig.kernels ('auto' | 'reference' | 'xla_cpu') and the matmul
dtype by ModelConfig.compute_dtype ('auto' | 'float32' | 'bfloat16'); 'auto' is resolved on
the host, once per process (kernels.auto). Model modules receive a resolved Numerics and call
`numerics.ops.<kernel>(..., numerics.dtype)`:

    numerics = numerics_for(cfg.model)         # e.g. Numerics('float32', 'xla_cpu')
    y = numerics.ops.dense(x, w, numerics.dtype)
"""
from dtpp_jax.model.kernels.auto import (cpu_info, describe, resolve_compute_dtype,
                                         resolve_config, resolve_kernels, resolve_model_config)
from dtpp_jax.model.kernels.numerics import Numerics, numerics_for
from dtpp_jax.model.kernels.sets import KERNEL_SETS, Kernels, kernel_set

__all__ = ["KERNEL_SETS", "Kernels", "Numerics", "cpu_info", "describe", "kernel_set",
           "numerics_for", "resolve_compute_dtype", "resolve_config", "resolve_kernels",
           "resolve_model_config"]

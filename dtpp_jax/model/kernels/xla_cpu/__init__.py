"""The kernel set tuned for XLA:CPU: hand-written reverse rules and layouts that keep XLA:CPU's
matmul library busy and memory traffic low (docs/kernels.md says why each exists).

Every function here computes what its namesake in kernels.reference computes; only the
derivative rules and the layout of the operands differ. Reverse mode only.
"""
from dtpp_jax.model.kernels.xla_cpu.feed_forward import feed_forward
from dtpp_jax.model.kernels.xla_cpu.layer_norm import layer_norm
from dtpp_jax.model.kernels.xla_cpu.matmul import (attention_logits, attention_mix,
                                                   batched_matmul, dense, kept_transpose,
                                                   weight_gradient)
from dtpp_jax.model.kernels.xla_cpu.pooling import max_pooled_matmul, mean_over_steps
from dtpp_jax.model.kernels.xla_cpu.scene_attention import dropped_scene_attention

__all__ = ["attention_logits", "attention_mix", "batched_matmul", "dense",
           "dropped_scene_attention", "feed_forward", "kept_transpose", "layer_norm",
           "max_pooled_matmul", "mean_over_steps", "weight_gradient"]

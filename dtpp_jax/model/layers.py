"""Basic layers shared by the encoder, decoder and cost: Linear, PartsLinear, LayerNorm, MLP,
FFN.

Every layer takes a resolved `numerics` (dtpp_jax.model.kernels.Numerics): its matmuls run
through the kernel set's functions on operands of the compute dtype with float32
accumulation; biases, normalisation and activations stay float32. Parameters are always
float32. Linear kernels are (in, out): y = x @ W + b; initialisers: model.initialization.
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
from flax import linen as nn

from dtpp_jax.model.broadcast import along_last
from dtpp_jax.model.dropout import dropout_words
from dtpp_jax.model.initialization import torch_uniform
from dtpp_jax.model.kernels import Numerics
from dtpp_jax.model.kernels.common import cast_einsum, gelu


def matmul(x, w, numerics: Numerics):
    """x (..., K) @ w (K, N) -> (..., N) float32 with the kernel set's dense (operands in the
    compute dtype). `w` is a weight, shared across a vmapped batch."""
    return numerics.ops.dense(x, w, numerics.dtype)


def einsum(spec: str, a, b, numerics: Numerics):
    """Two-operand einsum returning float32, operands cast to the compute dtype."""
    return cast_einsum(spec, a, b, numerics.dtype)


def add_last(x, v):
    """x (..., D) + v (D,) with explicit broadcasting (rank promotion is disabled)."""
    return x + along_last(v, x.ndim)


class Linear(nn.Module):
    """Dense layer: (..., in) -> (..., features); params kernel (in, features), bias (features,)."""

    features: int
    numerics: Numerics = Numerics()
    use_bias: bool = True

    @nn.compact
    def __call__(self, x):
        fan_in = x.shape[-1]
        kernel = self.param("kernel", torch_uniform(fan_in), (fan_in, self.features))
        y = matmul(x, kernel, self.numerics)
        if self.use_bias:
            y = add_last(y, self.param("bias", torch_uniform(fan_in), (self.features,)))
        return y


class LayerNorm(nn.Module):
    """LayerNorm over the last axis (the kernel set's layer_norm, eps 1e-5): (..., D) ->
    (..., D) float32; params scale (D,), bias (D,)."""

    numerics: Numerics = Numerics()

    @nn.compact
    def __call__(self, x):
        dim = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (dim,))
        bias = self.param("bias", nn.initializers.zeros, (dim,))
        return self.numerics.ops.layer_norm(x, scale, bias)


ACTIVATIONS = {"relu": jax.nn.relu, "elu": jax.nn.elu, "gelu": gelu, "none": lambda x: x}


class MLP(nn.Module):
    """Linear layers of widths `features` with `activation` between them (none after the last).

    (..., in) -> (..., features[-1]). Submodules are named layer_0, layer_1, ...
    """

    features: Sequence[int]
    activation: str = "relu"
    numerics: Numerics = Numerics()

    @nn.compact
    def __call__(self, x):
        act = ACTIVATIONS[self.activation]
        for i, width in enumerate(self.features):
            x = Linear(width, self.numerics, name=f"layer_{i}")(x)
            if i + 1 < len(self.features):
                x = act(x)
        return x


class PartsLinear(nn.Module):
    """A Linear layer on the concatenation of `parts` without building it:
    concat(parts) @ W + b = sum_i parts[i] @ W[rows_i] + b, so a part that is constant
    along some axes (shape 1 there) is projected once and broadcast.

    __call__(parts: same-rank arrays (..., F_i), broadcastable) -> (..., features).
    Params kernel (sum F_i, features), bias (features,), as Linear.
    """

    features: int
    numerics: Numerics = Numerics()

    @nn.compact
    def __call__(self, parts):
        fan_in = sum(p.shape[-1] for p in parts)
        kernel = self.param("kernel", torch_uniform(fan_in), (fan_in, self.features))
        bias = self.param("bias", torch_uniform(fan_in), (self.features,))
        start, total = 0, None
        for part in parts:
            term = matmul(part, kernel[start:start + part.shape[-1]], self.numerics)
            total, start = term if total is None else total + term, start + part.shape[-1]
        return add_last(total, bias)


class LinearParams(nn.Module):
    """A Linear layer's parameters without the layer: __call__(fan_in) -> (kernel (fan_in,
    features), bias (features,)), initialised as Linear's (for layers that fuse their matmuls)."""

    features: int

    @nn.compact
    def __call__(self, fan_in: int):
        kernel = self.param("kernel", torch_uniform(fan_in), (fan_in, self.features))
        return kernel, self.param("bias", torch_uniform(fan_in), (self.features,))


class FeedForward(nn.Module):
    """Transformer FFN: Linear(ff) -> exact GELU -> dropout -> Linear(dim). (..., D) -> (..., D).

    Parameters as two Linear layers (linear_in, linear_out); computed by the kernel set's
    feed_forward."""

    ff_dim: int
    dropout: float = 0.0
    numerics: Numerics = Numerics()

    @nn.compact
    def __call__(self, x, deterministic: bool = True):
        dim = x.shape[-1]
        w1, b1 = LinearParams(self.ff_dim, name="linear_in")(dim)
        w2, b2 = LinearParams(dim, name="linear_out")(self.ff_dim)
        rate = 0.0 if deterministic else self.dropout
        words = dropout_words(self) if rate > 0.0 else jnp.zeros((2,), jnp.uint32)
        return self.numerics.ops.feed_forward(x, w1, b1, w2, b2, words, rate,
                                              self.numerics.dtype)

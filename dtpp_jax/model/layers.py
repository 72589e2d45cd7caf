"""Basic layers shared by the encoder, decoder and cost: Linear, PartsLinear, LayerNorm, MLP,
FFN.

Every matmul goes through `matmul`/`einsum` so that `compute_dtype='bfloat16'` runs it in
bfloat16 with float32 accumulation; biases, normalisation and activations stay float32.
Parameters are always float32. Linear kernels are (in, out): y = x @ W + b.
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from dtpp_jax.model.broadcast import along_last
from dtpp_jax.model.dense_grad import dense
from dtpp_jax.model.dropout import dropout_words
from dtpp_jax.model.ffn import feed_forward, gelu
from dtpp_jax.model.norm import layer_norm



def dtype_of(name: str):
    """The jnp dtype for a config string ('float32' or 'bfloat16')."""
    if name not in ("float32", "bfloat16"):
        raise ValueError(f"cfg.model.compute_dtype must be 'float32' or 'bfloat16', got {name!r}")
    return jnp.float32 if name == "float32" else jnp.bfloat16


def matmul(x, w, compute_dtype=jnp.float32):
    """x (..., K) @ w (K, N) -> (..., N) float32, operands cast to `compute_dtype`.

    `w` is a weight (shared across a vmapped batch); the backward pass is dense_grad's
    (reverse mode only)."""
    return dense(x, w, compute_dtype)


def einsum(spec: str, a, b, compute_dtype=jnp.float32):
    """Two-operand einsum returning float32, operands cast to `compute_dtype`."""
    if compute_dtype == jnp.float32:
        return jnp.einsum(spec, a, b)
    return jnp.einsum(spec, a.astype(compute_dtype), b.astype(compute_dtype),
                      preferred_element_type=jnp.float32)


def add_last(x, v):
    """x (..., D) + v (D,) with explicit broadcasting (rank promotion is disabled)."""
    return x + along_last(v, x.ndim)


def _bucketed(draw, key, shape, dtype):
    """Draw `shape` from a 1-D sample whose length is the next power of two.

    Eager initialisation compiles one random kernel per distinct shape (slow on CPU);
    bucketing the length bounds that to a handful of kernels.
    """
    size = int(np.prod(shape))
    bucket = 1 << max(size - 1, 0).bit_length()
    return jnp.reshape(draw(key, (bucket,), dtype)[:size], shape)


def uniform_init(bound: float):
    """Initializer U(-bound, bound)."""

    def init(key, shape, dtype=jnp.float32):
        # Drawn on [0, 1) and scaled afterwards: a bound inside the random call would
        # compile one kernel per bound.
        return (2.0 * _bucketed(jax.random.uniform, key, shape, dtype) - 1.0) * bound

    return init


def normal_init(stddev: float):
    """Initializer N(0, stddev^2)."""

    def init(key, shape, dtype=jnp.float32):
        return stddev * _bucketed(jax.random.normal, key, shape, dtype)

    return init


def torch_uniform(scale_dim: int):
    """PyTorch's default Linear/LSTM init: U(-1/sqrt(fan), 1/sqrt(fan))."""
    return uniform_init(1.0 / np.sqrt(scale_dim))


class Linear(nn.Module):
    """Dense layer: (..., in) -> (..., features); params kernel (in, features), bias (features,)."""

    features: int
    compute_dtype: str = "float32"
    use_bias: bool = True

    @nn.compact
    def __call__(self, x):
        fan_in = x.shape[-1]
        kernel = self.param("kernel", torch_uniform(fan_in), (fan_in, self.features))
        y = matmul(x, kernel, dtype_of(self.compute_dtype))
        if self.use_bias:
            y = add_last(y, self.param("bias", torch_uniform(fan_in), (self.features,)))
        return y


class LayerNorm(nn.Module):
    """LayerNorm over the last axis; params scale (D,), bias (D,); eps 1e-5 (norm.layer_norm,
    with its own reverse rule)."""

    @nn.compact
    def __call__(self, x):
        dim = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (dim,))
        bias = self.param("bias", nn.initializers.zeros, (dim,))
        return layer_norm(x, scale, bias)


ACTIVATIONS = {"relu": jax.nn.relu, "elu": jax.nn.elu, "gelu": gelu, "none": lambda x: x}


class MLP(nn.Module):
    """Linear layers of widths `features` with `activation` between them (none after the last).

    (..., in) -> (..., features[-1]). Submodules are named layer_0, layer_1, ...
    """

    features: Sequence[int]
    activation: str = "relu"
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x):
        act = ACTIVATIONS[self.activation]
        for i, width in enumerate(self.features):
            x = Linear(width, self.compute_dtype, name=f"layer_{i}")(x)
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
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, parts):
        fan_in = sum(p.shape[-1] for p in parts)
        kernel = self.param("kernel", torch_uniform(fan_in), (fan_in, self.features))
        bias = self.param("bias", torch_uniform(fan_in), (self.features,))
        cdt, start, total = dtype_of(self.compute_dtype), 0, None
        for part in parts:
            term = matmul(part, kernel[start:start + part.shape[-1]], cdt)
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

    Parameters as two Linear layers (linear_in, linear_out); computed by
    dtpp_jax.model.ffn.feed_forward (one reverse rule for the whole layer)."""

    ff_dim: int
    dropout: float = 0.0
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x, deterministic: bool = True):
        dim = x.shape[-1]
        w1, b1 = LinearParams(self.ff_dim, name="linear_in")(dim)
        w2, b2 = LinearParams(dim, name="linear_out")(self.ff_dim)
        rate = 0.0 if deterministic else self.dropout
        words = dropout_words(self) if rate > 0.0 else jnp.zeros((2,), jnp.uint32)
        return feed_forward(x, w1, b1, w2, b2, words, rate, dtype_of(self.compute_dtype))

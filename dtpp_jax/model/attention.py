"""Multi-head attention: masked softmax, the encoder's self-attention layer, and the
decoder's cross-attention block with a factorised query (agent token + tree token).

Masks are explicit bools (True = attend). Masked logits are replaced by `mask_value`
(-1e9) in float32, so a fully masked row gets exactly uniform weights, as the reference's
additive -1e9 does (a -inf mask would give NaN).
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from dtpp_jax.model.dense_grad import batched_matmul, kept_transpose
from dtpp_jax.model.dropout import Dropout
from dtpp_jax.model.layers import (FeedForward, LayerNorm, Linear, add_last, dtype_of, einsum,
                                   matmul, torch_uniform)


def split_heads(x, num_heads: int):
    """(..., D) -> (..., H, D // H); head h holds channels [h*dh, (h+1)*dh)."""
    return jnp.reshape(x, x.shape[:-1] + (num_heads, x.shape[-1] // num_heads))


def merge_heads(x):
    """(..., H, dh) -> (..., H * dh)."""
    return jnp.reshape(x, x.shape[:-2] + (x.shape[-2] * x.shape[-1],))


def masked_softmax(logits, mask, mask_value: float):
    """Softmax over the last axis in float32; entries where `mask` is False get `mask_value`.

    logits: (..., K); mask: bool, broadcastable to logits with the same rank.
    """
    logits = jnp.where(mask, logits.astype(jnp.float32), jnp.float32(mask_value))
    return jax.nn.softmax(logits, axis=-1)


def _attention_matmul(spec: str, a, b, compute_dtype):
    """The encoder attention's two einsums (spec 'bqhd,bkhd->bhqk' or 'bhqk,bkhd->bqhd').

    In bfloat16 as batched matmuls over (batch x heads) on operands copied into canonical
    order (dense_grad.kept_transpose, batched_matmul): written as einsums, XLA folds the
    head transposes into the dots and runs them in float32 on converted copies."""
    if compute_dtype != jnp.bfloat16:
        return einsum(spec, a, b, compute_dtype)
    a, b = a.astype(compute_dtype), b.astype(compute_dtype)
    batch, heads = a.shape[0], (a.shape[2] if spec.startswith("bqhd") else a.shape[1])
    if spec == "bqhd,bkhd->bhqk":
        lhs = kept_transpose(a, (0, 2, 1, 3))  # (B, H, Q, dh)
        rhs = kept_transpose(b, (0, 2, 3, 1))  # (B, H, dh, K)
    elif spec == "bhqk,bkhd->bqhd":
        lhs, rhs = a, kept_transpose(b, (0, 2, 1, 3))  # (B, H, Q, K), (B, H, K, dh)
    else:
        raise ValueError(f"unsupported attention einsum {spec!r}")
    flat = lambda x: jnp.reshape(x, (batch * heads,) + x.shape[2:])  # noqa: E731
    out = batched_matmul(flat(lhs), flat(rhs), compute_dtype)
    out = jnp.reshape(out, (batch, heads) + out.shape[1:])
    return out if spec.endswith("bhqk") else jnp.transpose(out, (0, 2, 1, 3))


class SelfAttentionLayer(nn.Module):
    """Post-norm Transformer encoder layer (PyTorch's layout): x <- LN1(x + MHA(x)),
    x <- LN2(x + FFN(x)), with a key mask.

    __call__(x (B, S, D), key_valid (B, S) bool, deterministic) -> (B, S, D).
    """

    num_heads: int
    ff_dim: int
    dropout: float = 0.0
    compute_dtype: str = "float32"
    mask_value: float = -1e9

    @nn.compact
    def __call__(self, x, key_valid, deterministic: bool = True):
        dim = x.shape[-1]
        cdt = self.compute_dtype
        scale = np.float32(1.0 / np.sqrt(dim // self.num_heads))
        q = split_heads(Linear(dim, cdt, name="query")(x), self.num_heads) * scale
        k = split_heads(Linear(dim, cdt, name="key")(x), self.num_heads)
        v = split_heads(Linear(dim, cdt, name="value")(x), self.num_heads)
        logits = _attention_matmul("bqhd,bkhd->bhqk", q, k, dtype_of(cdt))
        probs = masked_softmax(logits, key_valid[:, None, None, :], self.mask_value)
        probs = Dropout(self.dropout)(probs, deterministic=deterministic)
        mixed = merge_heads(_attention_matmul("bhqk,bkhd->bqhd", probs, v, dtype_of(cdt)))
        attended = Linear(dim, cdt, name="out")(mixed)
        attended = Dropout(self.dropout)(attended, deterministic=deterministic)
        x = LayerNorm(name="norm_1")(x + attended)
        ff = FeedForward(self.ff_dim, self.dropout, cdt, name="ffn")(x, deterministic)
        ff = Dropout(self.dropout)(ff, deterministic=deterministic)
        return LayerNorm(name="norm_2")(x + ff)


class SplitQueryLinear(nn.Module):
    """The query projection of (agent token + tree token), applied to each part separately.

    Because the projection is linear, W(a + t) + b = (W a) + (W t + b): projecting the A agent
    tokens and the M*n tree tokens apart and broadcast-adding avoids A*M*n projections.
    __call__(agent (A, D), tree (M, n, D)) -> (agent @ W (A, F), tree @ W + b (M, n, F)).
    """

    features: int
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, agent, tree):
        fan_in = agent.shape[-1]
        kernel = self.param("kernel", torch_uniform(fan_in), (fan_in, self.features))
        bias = self.param("bias", torch_uniform(fan_in), (self.features,))
        cdt = dtype_of(self.compute_dtype)
        return matmul(agent, kernel, cdt), add_last(matmul(tree, kernel, cdt), bias)


# attend(q_agent (A, H, dh), q_tree (M, n, H, dh), keys, values, weights_dropout,
#   deterministic) -> (A, M, n, H, dh); `weights_dropout` is the block's Dropout module for
#   the attention weights (called on them, or its words() used by a kernel that drops them).
AttendFn = Callable[..., jax.Array]


class CrossAttentionBlock(nn.Module):
    """The reference decoder block: a = LN1(MHA(q, kv, kv)) (no residual from the query),
    out = LN2(a + FFN(a)).

    The query is agent token + tree token (projected apart, see SplitQueryLinear); the
    attention pattern is supplied by `attend` (scene tokens, or per-branch causal ego
    tokens). Keys/values are projected once per call from `memory` (..., D).
    __call__(agent (A, D), tree (M, n, D), memory, attend, deterministic) -> (A, M, n, D).
    """

    num_heads: int
    ff_dim: int
    dropout: float = 0.0
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, agent, tree, memory, attend: AttendFn, deterministic: bool = True):
        dim = agent.shape[-1]
        cdt = self.compute_dtype
        scale = np.float32(1.0 / np.sqrt(dim // self.num_heads))
        q_agent, q_tree = SplitQueryLinear(dim, cdt, name="query")(agent, tree)
        q_agent = split_heads(q_agent, self.num_heads) * scale
        q_tree = split_heads(q_tree, self.num_heads) * scale
        keys = split_heads(Linear(dim, cdt, name="key")(memory), self.num_heads)
        values = split_heads(Linear(dim, cdt, name="value")(memory), self.num_heads)
        weights_dropout = Dropout(self.dropout)
        mixed = merge_heads(attend(q_agent, q_tree, keys, values, weights_dropout,
                                   deterministic))
        attended = LayerNorm(name="norm_1")(Linear(dim, cdt, name="out")(mixed))
        ff = FeedForward(self.ff_dim, self.dropout, cdt, name="ffn")(attended, deterministic)
        return LayerNorm(name="norm_2")(attended + ff)

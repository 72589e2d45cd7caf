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

from dtpp_jax.model.dropout import Dropout
from dtpp_jax.model.kernels import Numerics
from dtpp_jax.model.initialization import torch_uniform
from dtpp_jax.model.layers import FeedForward, LayerNorm, Linear, add_last, matmul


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


class SelfAttentionLayer(nn.Module):
    """Post-norm Transformer encoder layer (PyTorch's layout): x <- LN1(x + MHA(x)),
    x <- LN2(x + FFN(x)), with a key mask.

    __call__(x (B, S, D), key_valid (B, S) bool, deterministic) -> (B, S, D).
    """

    num_heads: int
    ff_dim: int
    dropout: float = 0.0
    numerics: Numerics = Numerics()
    mask_value: float = -1e9

    @nn.compact
    def __call__(self, x, key_valid, deterministic: bool = True):
        dim, n = x.shape[-1], self.numerics
        scale = np.float32(1.0 / np.sqrt(dim // self.num_heads))
        q = split_heads(Linear(dim, n, name="query")(x), self.num_heads) * scale
        k = split_heads(Linear(dim, n, name="key")(x), self.num_heads)
        v = split_heads(Linear(dim, n, name="value")(x), self.num_heads)
        logits = n.ops.attention_logits(q, k, n.dtype)
        probs = masked_softmax(logits, key_valid[:, None, None, :], self.mask_value)
        probs = Dropout(self.dropout)(probs, deterministic=deterministic)
        mixed = merge_heads(n.ops.attention_mix(probs, v, n.dtype))
        attended = Linear(dim, n, name="out")(mixed)
        attended = Dropout(self.dropout)(attended, deterministic=deterministic)
        x = LayerNorm(n, name="norm_1")(x + attended)
        ff = FeedForward(self.ff_dim, self.dropout, n, name="ffn")(x, deterministic)
        ff = Dropout(self.dropout)(ff, deterministic=deterministic)
        return LayerNorm(n, name="norm_2")(x + ff)


class SplitQueryLinear(nn.Module):
    """The query projection of (agent token + tree token), applied to each part separately.

    Because the projection is linear, W(a + t) + b = (W a) + (W t + b): projecting the A agent
    tokens and the M*n tree tokens apart and broadcast-adding avoids A*M*n projections.
    __call__(agent (A, D), tree (M, n, D)) -> (agent @ W (A, F), tree @ W + b (M, n, F)).
    """

    features: int
    numerics: Numerics = Numerics()

    @nn.compact
    def __call__(self, agent, tree):
        fan_in = agent.shape[-1]
        kernel = self.param("kernel", torch_uniform(fan_in), (fan_in, self.features))
        bias = self.param("bias", torch_uniform(fan_in), (self.features,))
        n = self.numerics
        return matmul(agent, kernel, n), add_last(matmul(tree, kernel, n), bias)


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
    numerics: Numerics = Numerics()

    @nn.compact
    def __call__(self, agent, tree, memory, attend: AttendFn, deterministic: bool = True):
        dim, n = agent.shape[-1], self.numerics
        scale = np.float32(1.0 / np.sqrt(dim // self.num_heads))
        q_agent, q_tree = SplitQueryLinear(dim, n, name="query")(agent, tree)
        q_agent = split_heads(q_agent, self.num_heads) * scale
        q_tree = split_heads(q_tree, self.num_heads) * scale
        keys = split_heads(Linear(dim, n, name="key")(memory), self.num_heads)
        values = split_heads(Linear(dim, n, name="value")(memory), self.num_heads)
        weights_dropout = Dropout(self.dropout)
        mixed = merge_heads(attend(q_agent, q_tree, keys, values, weights_dropout,
                                   deterministic))
        attended = LayerNorm(n, name="norm_1")(Linear(dim, n, name="out")(mixed))
        ff = FeedForward(self.ff_dim, self.dropout, n, name="ffn")(attended, deterministic)
        return LayerNorm(n, name="norm_2")(attended + ff)

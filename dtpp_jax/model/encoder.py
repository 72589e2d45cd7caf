"""Scene encoder: ego/agent LSTMs, map point MLPs + positional encoding + chunk max-pool,
and post-norm Transformer fusion over the N = 1 + A + L*Q/10 + C*Qc/10 scene tokens.

Token order: [ego, A agents, lane chunks (lane-major), crosswalk chunks]. Validity comes from
the Scene's explicit masks: the ego token is always valid, an agent token iff agents_valid,
a map token iff all points of its chunk are valid. Masked input entries are zeroed before
encoding (the reference format's "missing = 0"), so their values never reach any output.
"""
from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from dtpp_jax.config import ModelConfig
from dtpp_jax.model.attention import SelfAttentionLayer
from dtpp_jax.model.kernels import Numerics, numerics_for
from dtpp_jax.model.layers import MLP
from dtpp_jax.model.lstm import LSTMWeights, run_lstms


def sinusoidal_encoding(length: int, dim: int) -> np.ndarray:
    """(length, dim) float32: even channels sin, odd channels cos of p * 10000^(-2j/dim)."""
    position = np.arange(length, dtype=np.float32)[:, None]
    rate = np.exp(np.arange(0, dim, 2, dtype=np.float32) * np.float32(-math.log(10000.0) / dim))
    angle = (position * rate[None, :].astype(np.float32)).astype(np.float32)
    encoding = np.zeros((length, dim), np.float32)
    encoding[:, 0::2] = np.sin(angle)
    encoding[:, 1::2] = np.cos(angle)
    return encoding


def chunk_validity(point_valid, chunk: int):
    """(E, Q) bool per point -> (E * Q / chunk,) bool: a chunk is valid iff all its points are."""
    num, points = point_valid.shape
    return jnp.all(jnp.reshape(point_valid, (num, points // chunk, chunk)), axis=-1).reshape(-1)


def token_validity(scene, *, cfg: ModelConfig):
    """(N,) bool validity of the scene tokens [ego, agents, lane chunks, crosswalk chunks]."""
    return jnp.concatenate([
        jnp.ones((1,), bool),
        scene.agents_valid,
        chunk_validity(scene.lanes_valid, cfg.map_chunk),
        chunk_validity(scene.crosswalks_valid, cfg.map_chunk),
    ])


def _zero_masked(values, valid):
    """Zero the entries of values (..., F) where valid (...) is False."""
    return jnp.where(valid[..., None], values, jnp.zeros_like(values))


class MapEncoder(nn.Module):
    """Point MLP (ReLU) + positional encoding, max-pool over chunks of `chunk` points.

    __call__(points (E, Q, F), encoding (Q, D)) -> (E * Q / chunk, D).
    """

    hidden: tuple
    dim: int
    chunk: int
    numerics: Numerics = Numerics()

    @nn.compact
    def __call__(self, points, encoding):
        num, count, _ = points.shape
        features = MLP(tuple(self.hidden) + (self.dim,), "relu", self.numerics,
                       name="point_net")(points)
        features = features + encoding[None]
        features = jnp.reshape(features, (num, count // self.chunk, self.chunk, self.dim))
        return jnp.reshape(jnp.max(features, axis=2), (num * count // self.chunk, self.dim))


class Encoder(nn.Module):
    """Scene -> fused tokens (N, D).

    __call__(ego_past (H, 7), agents_past (A, H, 11), lanes (L, Q, 7), crosswalks (C, Qc, 3),
             lane_pe (Q, D), crosswalk_pe (Qc, D), token_valid (N,) bool, deterministic)
      -> (N, D) float32. Masked entries must already be zeroed (see `encode`).
    Intermediates are sown under 'intermediates' for parity tests.
    """

    cfg: ModelConfig

    @nn.compact
    def __call__(self, ego_past, agents_past, lanes, crosswalks, lane_pe, crosswalk_pe,
                 token_valid, deterministic: bool = True):
        c, n = self.cfg, numerics_for(self.cfg)
        ego_weights = LSTMWeights(ego_past.shape[-1], c.dim, c.lstm_layers, name="ego_lstm")()
        agent_weights = LSTMWeights(agents_past.shape[-1], c.dim, c.lstm_layers,
                                    name="agent_lstm")()
        ego, agents = run_lstms([ego_weights, agent_weights], [ego_past[None], agents_past],
                                numerics=n)
        lane_tokens = MapEncoder(c.map_mlp_dims, c.dim, c.map_chunk, n,
                                 name="lane_encoder")(lanes, lane_pe)
        crosswalk_tokens = MapEncoder(c.map_mlp_dims, c.dim, c.map_chunk, n,
                                      name="crosswalk_encoder")(crosswalks, crosswalk_pe)
        for name, value in (("ego_encoding", ego[0]), ("agent_encodings", agents),
                            ("lane_encoding", lane_tokens),
                            ("crosswalk_encoding", crosswalk_tokens)):
            self.sow("intermediates", name, value)
        x = jnp.concatenate([ego, agents, lane_tokens, crosswalk_tokens], axis=0)[None]
        for layer in range(c.encoder_layers):
            x = SelfAttentionLayer(c.num_heads, c.ff_dim, c.dropout, n,
                                   c.mask_value, name=f"fusion_{layer}")(
                x, token_valid[None], deterministic)
            self.sow("intermediates", f"fusion_layer{layer}_output", x[0])
        return x[0]


def zeroed_inputs(scene):
    """The encoder's inputs with masked entries zeroed: (ego_past, agents_past, lanes, crosswalks)."""
    return (scene.ego_past.astype(jnp.float32),
            _zero_masked(scene.agents_past.astype(jnp.float32),
                         scene.agents_past_valid & scene.agents_valid[:, None]),
            _zero_masked(scene.lanes.astype(jnp.float32), scene.lanes_valid),
            _zero_masked(scene.crosswalks.astype(jnp.float32), scene.crosswalks_valid))


__all__ = ["Encoder", "MapEncoder", "chunk_validity", "sinusoidal_encoding", "token_validity",
           "zeroed_inputs"]

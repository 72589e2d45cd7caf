"""Public model functions (single scene, unbatched; callers vmap over scenes and jit).

params = {"params": trainable pytree {"encoder", "decoder", "ego_head", "cost"},
          "constants": {"lane_pe" (Q, D), "crosswalk_pe" (Qc, D)}}.
The constants are fixed positional encodings (not trained, not counted; gradients through
them are stopped): optimise params["params"] only.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dtpp_jax.config import Config
from dtpp_jax.model.cost import (CostNet, collision_feature, cost_from_features, ego_features,
                                 interaction_motion)
from dtpp_jax.model.decoder import Decoder, EgoHead
from dtpp_jax.model.initialization import initialise
from dtpp_jax.model.kernels import resolve_model_config
from dtpp_jax.model.encoder import Encoder, sinusoidal_encoding, token_validity, zeroed_inputs


@struct.dataclass
class Encoding:
    """Fused scene tokens. tokens (N, D) f32 [ego, agents, lane chunks, crosswalk chunks];
    token_valid (N,) bool."""

    tokens: Any
    token_valid: Any


@struct.dataclass
class CostOutput:
    """Branch costs. cost (M,) finite; scores (M,) = -cost, -inf where the branch is invalid;
    ego_features (M, 4); latent_features (M, L); collision_feature (M,) unweighted;
    weights (W,) softplus cost weights (W = 4 + L, + 1 with a learned collision weight, last);
    collision_weight () the weight applied to collision_feature."""

    cost: Any
    scores: Any
    ego_features: Any
    latent_features: Any
    collision_feature: Any
    weights: Any
    collision_weight: Any


@struct.dataclass
class TreeScores:
    """score_tree output. predictions (M, A_pred, T, 3) (x, y, heading); scores (M,) with -inf
    for padded branches; branch_valid (M,) bool; cost: the CostOutput."""

    predictions: Any
    scores: Any
    branch_valid: Any
    cost: CostOutput


def _modules(cfg: Config):
    """The four modules, built from the model config with 'auto' resolved on the host."""
    m = resolve_model_config(cfg.model)
    return (Encoder(m), Decoder(m), EgoHead(m, steps=cfg.scene.future_steps), CostNet(m))


def _rngs(dropout_key):
    return {} if dropout_key is None else {"dropout": dropout_key}


def param_shapes(cfg: Config) -> dict:
    """The params structure for `cfg` as jax.ShapeDtypeStruct leaves (no compilation)."""
    s, m = cfg.scene, cfg.model
    lane_tokens = s.num_lanes * s.lane_points // m.map_chunk
    cross_tokens = s.num_crosswalks * s.crosswalk_points // m.map_chunk
    num_tokens = 1 + s.num_agents + lane_tokens + cross_tokens
    a, dim = m.num_predicted_agents, m.dim
    f32 = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32)  # noqa: E731
    mask = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.bool_)  # noqa: E731
    inputs = {
        "encoder": (f32(s.history_steps, 7), f32(s.num_agents, s.history_steps, 11),
                    f32(s.num_lanes, s.lane_points, 7), f32(s.num_crosswalks, s.crosswalk_points, 3),
                    f32(s.lane_points, dim), f32(s.crosswalk_points, dim), mask(num_tokens)),
        "decoder": (f32(a, dim), f32(a, 3), mask(a), f32(num_tokens, dim), mask(num_tokens),
                    f32(1, m.steps_per_token, 6), mask(1)),
        "ego_head": (f32(dim),),
        "cost": (f32(1, a, m.steps_per_token, 5), f32(a, 5), mask(a), f32(dim)),
    }
    modules = dict(zip(("encoder", "decoder", "ego_head", "cost"), _modules(cfg)))

    def abstract_init(args):
        key = jax.random.PRNGKey(0)  # abstract only: no value is computed
        return {name: modules[name].init(key, *args[name])["params"] for name in modules}

    return {"params": jax.eval_shape(abstract_init, inputs),
            "constants": {"lane_pe": f32(s.lane_points, dim),
                          "crosswalk_pe": f32(s.crosswalk_points, dim)}}


def init_params(key, cfg: Config) -> dict:
    """Fresh parameters for `cfg` (plain pytree, see the module docstring).

    Host-side and deterministic in `key` (raw or typed PRNG key); call it outside jit/vmap.
    """
    s, m = cfg.scene, cfg.model
    constants = {"lane_pe": jnp.asarray(sinusoidal_encoding(s.lane_points, m.dim)),
                 "crosswalk_pe": jnp.asarray(sinusoidal_encoding(s.crosswalk_points, m.dim))}
    # Structure from abstract evaluation, values from numpy (see initialization.py).
    return {"params": initialise(param_shapes(cfg)["params"], key), "constants": constants}


def count_params(params) -> int:
    """Number of trainable scalars (params["params"]; constants are not counted)."""
    tree = params["params"] if isinstance(params, dict) and "params" in params else params
    return int(sum(x.size for x in jax.tree_util.tree_leaves(tree)))


def _encode(params, scene, cfg, dropout_key, capture):
    valid = token_validity(scene, cfg=cfg.model)
    constants = jax.lax.stop_gradient(params["constants"])
    out = _modules(cfg)[0].apply(
        {"params": params["params"]["encoder"]}, *zeroed_inputs(scene), constants["lane_pe"],
        constants["crosswalk_pe"], valid, dropout_key is None, rngs=_rngs(dropout_key),
        mutable=["intermediates"] if capture else False)
    return (out, valid) if capture else ((out, {}), valid)


def encode(params, scene, *, cfg: Config, dropout_key=None) -> Encoding:
    """Encode one scene: Encoding with tokens (N, D), token_valid (N,).

    N = 1 + A + L*Q/10 + C*Qc/10 (236 for the default sizes). dropout_key=None: eval mode.
    """
    (tokens, _), valid = _encode(params, scene, cfg, dropout_key, capture=False)
    return Encoding(tokens=tokens, token_valid=valid)


def encode_intermediates(params, scene, *, cfg: Config) -> tuple[Encoding, dict]:
    """encode() in eval mode plus its intermediates {name: array} (for parity debugging)."""
    (tokens, state), valid = _encode(params, scene, cfg, None, capture=True)
    inter = {k: v[0] for k, v in state["intermediates"].items()}
    return Encoding(tokens=tokens, token_valid=valid), inter


def _agent_inputs(scene, cfg: Config):
    """Present pose (A_pred, 3), attributes (A_pred, 5) and validity (A_pred,) of the
    predicted agents, zeroed where masked."""
    a = cfg.model.num_predicted_agents
    valid = scene.agents_valid[:a]
    present = jnp.where((valid & scene.agents_past_valid[:a, -1])[:, None],
                        scene.agents_past[:a, -1].astype(jnp.float32), 0.0)
    return present[:, :3], present[:, 6:11], valid


def _decode(params, encoding, scene, ego_tree, branch_valid, cfg, dropout_key, capture):
    pose, _, agent_valid = _agent_inputs(scene, cfg)
    a = cfg.model.num_predicted_agents
    return _modules(cfg)[1].apply(
        {"params": params["params"]["decoder"]}, encoding.tokens[1:1 + a], pose, agent_valid,
        encoding.tokens, encoding.token_valid, ego_tree.astype(jnp.float32), branch_valid,
        dropout_key is None, rngs=_rngs(dropout_key),
        mutable=["intermediates"] if capture else False)


def decode(params, encoding: Encoding, scene, ego_tree, branch_valid, *, cfg: Config,
           dropout_key=None):
    """Predict every predicted agent's future under every branch.

    ego_tree: (M, T, 6) f32 [x, y, yaw, v, a, curvature], T a static multiple of 10 (<= 80);
    branch_valid: (M,) bool. Returns (M, A_pred, T, 3) (x, y, heading), ego frame, m / rad.
    """
    return _decode(params, encoding, scene, ego_tree, branch_valid, cfg, dropout_key, False)


def decode_intermediates(params, encoding, scene, ego_tree, branch_valid, *, cfg: Config):
    """decode() in eval mode plus its intermediates {name: array} (for parity debugging)."""
    out, state = _decode(params, encoding, scene, ego_tree, branch_valid, cfg, None, True)
    return out, {k: v[0] for k, v in state["intermediates"].items()}


def ego_head(params, encoding: Encoding, *, cfg: Config):
    """Auxiliary ego plan (future_steps, 3) (x, y, heading) from the ego token."""
    return _modules(cfg)[2].apply({"params": params["params"]["ego_head"]}, encoding.tokens[0])


def branch_cost(params, encoding: Encoding, scene, ego_tree, predictions, branch_valid, *,
                cfg: Config, weights_override=None, collision_weight_override=None) -> CostOutput:
    """Cost and score of every branch.

    ego_tree (M, T, 6); predictions (M, A_pred, T, 3); branch_valid (M,) bool.
    weights_override (W,) replaces the decoded cost weights (same layout as CostOutput.weights,
    e.g. to take jax.grad w.r.t. them); collision_weight_override () replaces the collision
    weight. A learned collision weight is raised to cfg.planner.min_collision_weight.
    Returns CostOutput (scores -inf where not branch_valid).
    """
    m = cfg.model
    _, attributes, agent_valid = _agent_inputs(scene, cfg)
    ego_tree = ego_tree.astype(jnp.float32)
    motion = interaction_motion(ego_tree, predictions, dt=cfg.scene.dt)
    weight_input = (jnp.ones((m.dim,), jnp.float32) if m.cost_weights == "constant"
                    else encoding.tokens[0])
    latent, weights = _modules(cfg)[3].apply({"params": params["params"]["cost"]},
                                             motion, attributes, agent_valid, weight_input)
    if weights_override is not None:
        weights = jnp.asarray(weights_override, jnp.float32)
    if collision_weight_override is not None:
        collision_weight = jnp.asarray(collision_weight_override, jnp.float32)
    elif m.learned_collision_weight:
        collision_weight = jnp.maximum(weights[-1], cfg.planner.min_collision_weight)
    else:
        collision_weight = jnp.float32(m.collision_weight)
    ego_feats = ego_features(ego_tree, dt=cfg.scene.dt)
    collision = collision_feature(ego_tree, predictions, agent_valid, scale=m.collision_scale)
    cost = cost_from_features(ego_feats, latent, collision, weights, collision_weight)
    scores = jnp.where(branch_valid, -cost, -jnp.inf)
    return CostOutput(cost=cost, scores=scores, ego_features=ego_feats, latent_features=latent,
                      collision_feature=collision, weights=weights,
                      collision_weight=collision_weight)


def branch_validity(ego_tree, timesteps: int):
    """(M,) bool: a branch is valid iff its first `timesteps` rows are not all zero.

    Only for zero-padded trees at the boundary (the original's loader layout).
    """
    return jnp.any(ego_tree[:, :timesteps] != 0, axis=(1, 2))


def score_tree(params, cfg: Config, scene, ego_tree, timesteps: int, *,
               encoding: Encoding | None = None) -> TreeScores:
    """Parity entry point: predictions and scores of a zero-padded tree.

    ego_tree: (M, 80, 6) as the original's loader builds it (padded branches all zero);
    timesteps: static, 30 (stage 1) or 80 (stage 2); the first `timesteps` steps are used.
    Returns TreeScores with predictions (M, A_pred, timesteps, 3) and scores (M,).
    """
    branch_valid = branch_validity(ego_tree, timesteps)
    tree = ego_tree[:, :timesteps]
    if encoding is None:
        encoding = encode(params, scene, cfg=cfg)
    predictions = decode(params, encoding, scene, tree, branch_valid, cfg=cfg)
    cost = branch_cost(params, encoding, scene, tree, predictions, branch_valid, cfg=cfg)
    return TreeScores(predictions=predictions, scores=cost.scores, branch_valid=branch_valid,
                      cost=cost)

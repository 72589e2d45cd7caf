"""Import the original PyTorch model's weights (state-dict names) into our params.

`state` maps "encoder/<name>" / "decoder/<name>" to numpy arrays, the PyTorch state_dict
names exactly (as stored under "param/" in the golden file). PyTorch Linear weights are
(out, in) and are transposed into our (in, out) kernels; packed attention projections
(in_proj_weight (3D, D)) are split into query, key and value. The positional-encoding
buffers are loaded into params["constants"]; `casual_mask` / `time_index` are checked
and dropped (the decoder builds its per-branch causal pattern itself).
"""
from __future__ import annotations

import os
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from dtpp_jax.config import Config

_BUFFERS = ("decoder/casual_mask", "decoder/time_index")


def _linear(ours: str, theirs: str) -> list[tuple[str, str, str]]:
    return [(f"{ours}/kernel", f"{theirs}.weight", "T"), (f"{ours}/bias", f"{theirs}.bias", "")]


def _mlp(ours: str, theirs: str, indices: tuple[int, ...]) -> list[tuple[str, str, str]]:
    rows = []
    for k, index in enumerate(indices):
        rows += _linear(f"{ours}/layer_{k}", f"{theirs}.{index}")
    return rows


def _norm(ours: str, theirs: str) -> list[tuple[str, str, str]]:
    return [(f"{ours}/scale", f"{theirs}.weight", ""), (f"{ours}/bias", f"{theirs}.bias", "")]


def _attention(ours: str, packed: str, out: str) -> list[tuple[str, str, str]]:
    rows = []
    for part, name in enumerate(("query", "key", "value")):
        rows += [(f"{ours}/{name}/kernel", f"{packed}.in_proj_weight", f"T{part}"),
                 (f"{ours}/{name}/bias", f"{packed}.in_proj_bias", f"S{part}")]
    return rows + _linear(f"{ours}/out", out)


def _lstm(ours: str, theirs: str, layers: int) -> list[tuple[str, str, str]]:
    rows = []
    for k in range(layers):
        rows += [(f"{ours}/w_ih_l{k}", f"{theirs}.weight_ih_l{k}", "T"),
                 (f"{ours}/w_hh_l{k}", f"{theirs}.weight_hh_l{k}", "T"),
                 (f"{ours}/b_ih_l{k}", f"{theirs}.bias_ih_l{k}", ""),
                 (f"{ours}/b_hh_l{k}", f"{theirs}.bias_hh_l{k}", "")]
    return rows


def _block(ours: str, theirs: str) -> list[tuple[str, str, str]]:
    return (_attention(ours, f"{theirs}.cross_attention", f"{theirs}.cross_attention.out_proj")
            + _norm(f"{ours}/norm_1", f"{theirs}.norm_1") + _norm(f"{ours}/norm_2", f"{theirs}.norm_2")
            + _linear(f"{ours}/ffn/linear_in", f"{theirs}.ffn.0")
            + _linear(f"{ours}/ffn/linear_out", f"{theirs}.ffn.3"))


def parameter_map(cfg: Config) -> list[tuple[str, str, str]]:
    """Rows (our path under params["params"], their state name, transform).

    transform: "" copy, "T" transpose, "T<i>" / "S<i>" the i-th third of a packed
    projection (transposed weight / bias).
    """
    m = cfg.model
    enc = (_lstm("encoder/ego_lstm", "encoder/ego_encoder.motion", m.lstm_layers)
           + _lstm("encoder/agent_lstm", "encoder/agent_encoder.motion", m.lstm_layers)
           + _mlp("encoder/lane_encoder/point_net", "encoder/lane_encoder.point_net", (0, 2, 4))
           + _mlp("encoder/crosswalk_encoder/point_net", "encoder/crosswalk_encoder.point_net",
                  (0, 2, 4)))
    for layer in range(m.encoder_layers):
        ours, theirs = f"encoder/fusion_{layer}", f"encoder/fusion_encoder.layers.{layer}"
        enc += (_attention(ours, f"{theirs}.self_attn", f"{theirs}.self_attn.out_proj")
                + _linear(f"{ours}/ffn/linear_in", f"{theirs}.linear1")
                + _linear(f"{ours}/ffn/linear_out", f"{theirs}.linear2")
                + _norm(f"{ours}/norm_1", f"{theirs}.norm1")
                + _norm(f"{ours}/norm_2", f"{theirs}.norm2"))
    dec = ([("decoder/time_embedding", "decoder/time_embed.weight", "")]
           + _mlp("decoder/ego_step_mlp", "decoder/ego_traj_encoder", (0, 2))
           + _block("decoder/scene_block", "decoder/environment_decoder")
           + _block("decoder/ego_block", "decoder/ego_condition_decoder")
           + _mlp("decoder/trajectory_head", "decoder/agent_traj_decoder.traj_decoder", (0, 2))
           + _mlp("ego_head/mlp", "decoder/ego_traj_decoder", (0, 2))
           + _linear("cost/interaction_encoder_0", "decoder/scorer.interaction_feature_encoder.0")
           + _linear("cost/interaction_encoder_1", "decoder/scorer.interaction_feature_encoder.2")
           + _mlp("cost/interaction_decoder", "decoder/scorer.interaction_feature_decoder", (0, 2))
           + _mlp("cost/weights_mlp", "decoder/scorer.weights_decoder", (0, 2)))
    return enc + dec


CONSTANT_MAP = (("lane_pe", "encoder/lane_encoder.position_encode.pe"),
                ("crosswalk_pe", "encoder/crosswalk_encoder.position_encode.pe"))


def _transform(value: np.ndarray, how: str) -> np.ndarray:
    if how == "":
        return value
    if how == "T":
        return value.T
    part = int(how[1:])
    third = value.shape[0] // 3
    piece = value[part * third:(part + 1) * third]
    return piece.T if how[0] == "T" else piece


def load_state(source: Any) -> dict[str, np.ndarray]:
    """A state mapping from a dict, a golden-style .npz ("param/..." keys) or a .pth file.

    A .pth may hold {"encoder": state_dict, "decoder": state_dict} or flat "encoder/..."
    names; torch is imported lazily and only for .pth files.
    """
    if isinstance(source, Mapping):
        return {k: np.asarray(v) for k, v in source.items()}
    path = os.fspath(source)
    if path.endswith(".npz"):
        with np.load(path, allow_pickle=False) as data:
            return {k[len("param/"):]: data[k] for k in data.files if k.startswith("param/")}
    try:
        import torch
    except ImportError as err:
        raise ImportError(f"{path}: reading a .pth file needs torch, which is not installed; "
                          f"pass a dict of numpy arrays instead") from err
    loaded = torch.load(path, map_location="cpu", weights_only=True)
    flat: dict[str, np.ndarray] = {}
    for key, value in loaded.items():
        if isinstance(value, Mapping):
            flat.update({f"{key}/{k}": v.detach().cpu().numpy() for k, v in value.items()})
        else:
            flat[key] = value.detach().cpu().numpy()
    return flat


def import_reference_state(state: Any, *, cfg: Config = Config()) -> dict:
    """Params (see dtpp_jax.model.api) from the original's state dict.

    state: mapping "encoder/<name>" / "decoder/<name>" -> array, or a path (.npz with
    "param/" keys, or .pth when torch is installed). cfg: the model configuration the
    weights belong to (defaults = the reference sizes). Raises KeyError naming a missing
    or unexpected key and ValueError naming a key with a wrong shape or non-finite values.
    """
    from dtpp_jax.model.api import param_shapes

    state = load_state(state)
    template = param_shapes(cfg)
    flat_template = {"/".join(str(k.key) for k in path): leaf for path, leaf
                     in jax.tree_util.tree_flatten_with_path(template["params"])[0]}
    rows = parameter_map(cfg)
    ours_seen = {ours for ours, _, _ in rows}
    if ours_seen != set(flat_template):
        missing = sorted(set(flat_template) - ours_seen)
        raise KeyError(f"import map does not cover parameters {missing[:5]} for config "
                       f"{cfg.name!r} (axis_attention / learned weights have no reference)")
    used = set(_BUFFERS)
    values: dict[str, np.ndarray] = {}
    for ours, theirs, how in rows:
        if theirs not in state:
            raise KeyError(f"reference state: missing key {theirs!r} (for {ours}, expected "
                           f"shape {_their_shape(flat_template[ours].shape, how)})")
        value = _transform(np.asarray(state[theirs], np.float32), how)
        expected = tuple(flat_template[ours].shape)
        if value.shape != expected:
            raise ValueError(f"reference state: key {theirs!r} gives shape {value.shape} for "
                             f"{ours}, expected {expected}")
        _check_finite(theirs, value)
        values[ours] = value
        used.add(theirs)
    constants = {}
    for ours, theirs in CONSTANT_MAP:
        expected = tuple(template["constants"][ours].shape)
        if theirs not in state:
            raise KeyError(f"reference state: missing key {theirs!r} (expected shape "
                           f"(1,) + {expected})")
        value = np.asarray(state[theirs], np.float32).reshape(-1, expected[-1])
        if value.shape != expected:
            raise ValueError(f"reference state: key {theirs!r} has {value.shape} rows, "
                             f"expected {expected}")
        _check_finite(theirs, value)
        constants[ours] = value
        used.add(theirs)
    unexpected = sorted(set(state) - used)
    if unexpected:
        raise KeyError(f"reference state: unexpected keys {unexpected[:5]}")
    return {"params": _nest(values),
            "constants": {k: jnp.asarray(v) for k, v in constants.items()}}


def _their_shape(shape: tuple, how: str) -> tuple:
    if how.startswith("T"):
        shape = shape[::-1]
    if len(how) == 2:
        shape = (3 * shape[0],) + tuple(shape[1:])
    return tuple(shape)


def _check_finite(key: str, value: np.ndarray) -> None:
    if not np.all(np.isfinite(value)):
        raise ValueError(f"reference state: key {key!r} contains NaN or Inf")


def _nest(flat: dict[str, np.ndarray]) -> dict:
    tree: dict = {}
    for path, value in flat.items():
        node = tree
        *parents, leaf = path.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = jnp.asarray(value)
    return tree

"""Frozen, keyword-only configuration dataclasses for every knob of dtpp-jax.

Presets live in `configs/` (paper, reference, cpu, tiny); each exposes `get_config()`.
All configs are hashable, so they can be passed to `jax.jit` as static arguments. The
simulator's, the closed-loop world's and the evaluation's sections are defined beside this
module (config_sim, config_eval) and held by `Config` like the others.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Literal

from dtpp_jax.config_eval import BaselineConfig, OpenLoopConfig
from dtpp_jax.config_sim import SimConfig, WorldConfig


@dataclasses.dataclass(frozen=True, kw_only=True)
class SceneConfig:
    """Fixed array sizes of one Scene (see dtpp_jax/scene.py for the fields)."""

    num_agents: int = 20  # A: neighbours encoded
    history_steps: int = 21  # H: t = -2.0 .. 0.0 s at 10 Hz
    future_steps: int = 80  # t = 0.1 .. 8.0 s
    num_lanes: int = 40  # L
    lane_points: int = 50  # Q for lanes
    num_crosswalks: int = 5  # C
    crosswalk_points: int = 30
    num_route_lanes: int = 10
    route_points: int = 50
    num_paths: int = 3  # P reference paths
    path_samples: int = 1500  # S: 0.1 m spacing -> 150 m
    dt: float = 0.1  # s


@dataclasses.dataclass(frozen=True, kw_only=True)
class ModelConfig:
    """Encoder, decoder and cost sizes and switches."""

    dim: int = 256  # D
    num_heads: int = 8
    encoder_layers: int = 3
    ff_dim: int = 1024
    dropout: float = 0.1
    # Dropout on the decoder's attention weights (the reference's nn.MultiheadAttention does
    # it). Off, dropout on the FFN and block outputs stays; the training step's speed does not
    # depend on it (the weights are built once either way: dropped_scene_attention).
    attention_dropout: bool = True
    lstm_layers: int = 2
    map_mlp_dims: tuple[int, ...] = (64, 128)  # point MLP hidden widths; last layer is `dim`
    map_chunk: int = 10  # points per map token (max-pool window)
    ego_step_hidden: int = 64  # ego tree step MLP 6 -> 64 -> D
    traj_decoder_hidden: int = 128  # 2D -> 128 -> 30
    num_predicted_agents: int = 10
    max_time_tokens: int = 8  # one token per second of the 8 s horizon
    steps_per_token: int = 10
    # Multi-axis self-attention over the agent and branch axes (paper); the code has none.
    axis_attention: bool = False
    # Cost: 'constant' feeds ones to the weight MLP (reference code); 'context' feeds the
    # ego encoding (paper).
    cost_weights: Literal["constant", "context"] = "constant"
    num_latent_features: int = 4  # 4 in the code, 5 in the paper
    cost_hidden: int = 64
    interaction_dim: int = 256
    learned_collision_weight: bool = False  # paper: learned; code: fixed
    collision_weight: float = 10.0  # used when not learned
    collision_scale: float = 0.2  # exp(-scale * d^2)
    # Matmul operand dtype: 'float32', 'bfloat16' (f32 accumulation; softmax, norms and
    # losses stay f32) or 'auto' (bf16 only where the CPU runs bf16 matmuls faster).
    compute_dtype: str = "float32"
    # Kernel set (dtpp_jax.model.kernels): 'reference' (plain jnp, autodiff), 'xla_cpu'
    # (hand-written reverse rules tuned for XLA:CPU) or 'auto' (the tuned set where it was
    # measured to win). 'auto' is resolved on the host (configs.load, model construction).
    kernels: str = "auto"
    # Mask value for attention logits; additive -1e9 in f32 reproduces the reference's
    # uniform attention on fully masked rows.
    mask_value: float = -1e9

    def __post_init__(self):
        for key, allowed in (("compute_dtype", ("auto", "float32", "bfloat16")),
                             ("kernels", ("auto", "reference", "xla_cpu"))):
            if getattr(self, key) not in allowed:
                raise ValueError(f"model.{key} must be one of {allowed}, "
                                 f"got {getattr(self, key)!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class PlannerConfig:
    """Tree policy planner (Algorithm 1) sizes and rules."""

    first_stage_horizon: float = 3.0  # s
    horizon: float = 8.0  # s
    first_stage_speeds: int = 10  # target speeds per path, stage 1
    second_stage_speeds: int = 5  # target speeds per path, stage 2
    first_stage_speed_window: tuple[float, float] = (-12.0, 7.2)  # v0 + window, m/s
    second_stage_speed_window: tuple[float, float] = (-5.0, 5.0)
    max_branches: int = 30  # M per stage
    keep_nodes: int = 5  # K, masked top-k after stage 1
    dedup_distance: float = 0.5  # m, endpoint de-duplication
    path_pass_distance: float = 0.1  # m, a path "passes" a node's end point
    path_spacing: float = 0.1  # m
    # Stage-2 selection when more than max_branches children exist.
    child_selection: Literal["deterministic", "gumbel"] = "deterministic"
    dynamic_limits: bool = False  # the code keeps them off
    speed_range: tuple[float, float] = (0.0, 15.0)
    accel_range: tuple[float, float] = (-5.0, 3.0)
    max_lateral_accel: float = 3.0
    max_curvature: float = 0.3
    default_speed_limit: float = 15.0  # m/s, offline (13 m/s online)
    # Reproduce the reference's wrap-around for negative arc-length indices.
    wrap_negative_index: bool = False
    # Closed-loop continuity (docs/closed_loop.md): each branch pays this weight x its mean
    # distance (m) to the previous step's plan; 0 (off) keeps the reference's choices.
    switching_weight: float = 0.0
    # A floor under a learned collision weight (model.learned_collision_weight): the cost
    # uses max(learned, this); 0 (off) keeps the learned weight (docs/training.md).
    min_collision_weight: float = 0.0
    # The safe plan without a usable branch: brake at this rate (m/s^2) to a stop along the
    # best path (planner.fallback).
    fallback_decel: float = 2.0


@dataclasses.dataclass(frozen=True, kw_only=True)
class LossConfig:
    """Training objective weights (total = stage1 + stage2_weight * stage2)."""

    stage2_weight: float = 0.2
    irl_weight: float = 1.0  # paper alpha = 0.1
    aux_weight: float = 0.1  # auxiliary ego head
    cost_weight_reg: float = 0.01  # mean squared cost weights
    smooth_l1_beta: float = 1.0
    # Label-matching: a sample counts only if its closest candidate ends within these (m).
    max_label_distance: tuple[float, float] = (1.5, 4.0)
    teacher_forcing_steps: int = 0  # keep the truth-closest node among the K for this many steps
    wrap_heading: bool = True  # wrap heading errors in the losses (the reference does not)
    # Finite stand-in for -inf inside softmax / cross-entropy.
    masked_logit: float = -1e9


@dataclasses.dataclass(frozen=True, kw_only=True)
class OptimConfig:
    """AdamW + step schedule."""

    learning_rate: float = 2e-4
    weight_decay: float = 1e-2
    grad_clip_norm: float = 5.0
    batch_size: int = 16
    # Learning rate halves every `decay_every` epochs after `decay_start` epochs.
    decay_start_epochs: int = 0
    decay_every_epochs: int = 5
    decay_factor: float = 0.5
    epochs: int = 30
    max_steps: int = 0  # 0 = epochs decide


@dataclasses.dataclass(frozen=True, kw_only=True)
class Config:
    """Everything one experiment needs."""

    name: str = "reference"
    scene: SceneConfig = SceneConfig()
    model: ModelConfig = ModelConfig()
    planner: PlannerConfig = PlannerConfig()
    loss: LossConfig = LossConfig()
    optim: OptimConfig = OptimConfig()
    sim: SimConfig = SimConfig()  # closed-loop simulator and nuPlan's metrics
    world: WorldConfig = WorldConfig()  # closed-loop world sizes and radii
    open_loop: OpenLoopConfig = OpenLoopConfig()  # nuPlan's open-loop score
    baselines: BaselineConfig = BaselineConfig()  # IDM and PDM-Closed-style planners
    seed: int = 0


def replace(cfg: Any, **overrides: Any) -> Any:
    """Return `cfg` with dotted overrides applied, e.g. replace(cfg, **{'model.dim': 128}).

    Raises KeyError naming the unknown key, ValueError for a value of the wrong type.
    """
    for dotted, value in overrides.items():
        cfg = _replace_one(cfg, dotted.split("."), value, dotted)
    return cfg


def _replace_one(node: Any, path: list[str], value: Any, dotted: str) -> Any:
    fields = {f.name: f for f in dataclasses.fields(node)}
    head = path[0]
    if head not in fields:
        raise KeyError(f"unknown config key {dotted!r}: {type(node).__name__} has no field "
                       f"{head!r} (fields: {', '.join(sorted(fields))})")
    current = getattr(node, head)
    if len(path) > 1:
        if not dataclasses.is_dataclass(current):
            raise KeyError(f"unknown config key {dotted!r}: {head!r} is not a section")
        return dataclasses.replace(node, **{head: _replace_one(current, path[1:], value, dotted)})
    return dataclasses.replace(node, **{head: _coerce(current, value, dotted)})


def _coerce(current: Any, value: Any, dotted: str) -> Any:
    """Parse command-line strings into the type of the current value."""
    if dataclasses.is_dataclass(current):
        raise KeyError(f"config key {dotted!r} is a section, not a value")
    if not isinstance(value, str) or isinstance(current, str):
        return value
    if isinstance(current, bool):
        if value.lower() in ("1", "true", "yes"):
            return True
        if value.lower() in ("0", "false", "no"):
            return False
        raise ValueError(f"config key {dotted!r} expects a bool, got {value!r}")
    if isinstance(current, (int, float)):
        try:
            return type(current)(value)
        except ValueError as err:
            raise ValueError(f"config key {dotted!r} expects {type(current).__name__}, "
                             f"got {value!r}") from err
    if isinstance(current, tuple):
        parts = [p for p in value.strip("()[]").split(",") if p.strip()]
        kind = type(current[0]) if current else float
        return tuple(kind(p) for p in parts)
    return value


def to_dict(cfg: Any) -> dict:
    """Nested plain-dict view (for JSON beside checkpoints)."""
    return dataclasses.asdict(cfg)


def from_dict(data: dict, template: Any = None) -> Any:
    """Inverse of `to_dict` (tuples restored), onto `template` (default: Config()).

    Sections and keys missing from `data` keep the template's values, so a config saved
    before a section existed still loads; an unknown key raises KeyError.
    """
    node = Config() if template is None else template
    fields = {f.name for f in dataclasses.fields(node)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in fields:
            raise KeyError(f"unknown config key {key!r} for {type(node).__name__}")
        current = getattr(node, key)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            kwargs[key] = from_dict(value, current)
        else:
            kwargs[key] = _tuples(value)
    return dataclasses.replace(node, **kwargs)


def _tuples(value: Any) -> Any:
    """JSON lists (nested) back to tuples."""
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value

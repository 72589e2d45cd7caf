"""Every planner behind one signature (planner.interface): (params, PlannerInput, key) ->
PlannerResult.

    planner = make_planner("pdm_closed", cfg=cfg)
    result = jax.jit(jax.vmap(planner, in_axes=(None, 0, 0)))(params, inputs, keys)

Names (PLANNERS):
  dtpp               plan() with the learned cost and masked top-k pruning;
  dtpp_no_prune      the same without pruning (every stage-1 node is expanded);
  tpp                TPP-style: the same tree and predictor, no pruning (as in the paper's
                     ablation table) and a fixed hand-written cost (`tpp_cost_weights`);
  constant_velocity  straight ahead at the current speed;
  idm                IDM along the route centreline (eval/baselines/);
  pdm_closed         PDM-Closed-style rule planner (eval/baselines/);
  log_replay         the logged expert future.
Baselines ignore `params` and `key`. A plan that is not finite, or a planner without a usable
input (no reference path, no complete tree leaf), falls back to the safe plan
(planner.fallback.stopping_plan: brake at cfg.planner.fallback_decel to a stop along the best
node's path, the best reference path, or straight ahead) and reports valid = False.
In closed loop the tree planners also see the previous step's plan (PlannerInput
previous_plan) for the switching term (cfg.planner.switching_weight).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from dtpp_jax import model
from dtpp_jax.config import Config, ModelConfig
from dtpp_jax.eval import baselines
from dtpp_jax.planner.fallback import stopping_plan
from dtpp_jax.planner.interface import PlannerFn, PlannerInput, PlannerResult
from dtpp_jax.planner.plan import plan as dtpp_plan
from dtpp_jax.scene import Scene

PLANNERS: tuple[str, ...] = ("dtpp", "dtpp_no_prune", "tpp", "constant_velocity", "idm",
                             "pdm_closed", "log_replay")

# TPP's hand-written cost: ego feature weights in model.EGO_FEATURE_NAMES order (progress,
# |acceleration|, |jerk|, lateral acceleration), latent features off, collision x10.
TPP_EGO_WEIGHTS = (1.0, 0.5, 0.5, 0.5)
TPP_COLLISION_WEIGHT = 10.0


def tpp_cost_weights(*, cfg: ModelConfig) -> jax.Array:
    """The fixed TPP cost weights (W,) f32 in CostOutput.weights layout:
    TPP_EGO_WEIGHTS, then 0 for each latent feature, then TPP_COLLISION_WEIGHT when the model
    learns its collision weight (otherwise cfg.collision_weight applies, 10 by default)."""
    latent = (0.0,) * cfg.num_latent_features
    collision = (TPP_COLLISION_WEIGHT,) if cfg.learned_collision_weight else ()
    weights = jnp.asarray(TPP_EGO_WEIGHTS + latent + collision, jnp.float32)
    if weights.shape[0] != model.num_cost_weights(cfg=cfg):  # the CostOutput layout changed
        raise ValueError(f"TPP weights have {weights.shape[0]} entries, the model expects "
                         f"{model.num_cost_weights(cfg=cfg)}")
    return weights


def constant_velocity_plan(scene: Scene, *, cfg: Config) -> jax.Array:
    """(80, 3) poses straight ahead (heading 0) at the current speed |ego_past[-1, vx, vy]|."""
    steps = cfg.scene.future_steps
    times = jnp.arange(1, steps + 1, dtype=jnp.float32) * cfg.scene.dt
    speed = jnp.hypot(scene.ego_past[-1, 3], scene.ego_past[-1, 4]).astype(jnp.float32)
    zeros = jnp.zeros((steps,), jnp.float32)
    return jnp.stack([speed * times, zeros, zeros], axis=-1)


def safe_plan(scene: Scene, *, cfg: Config, path_index=None) -> jax.Array:
    """(80, 3) the fallback: brake at cfg.planner.fallback_decel to a stop along path
    `path_index` () (default: the best usable one), else straight ahead."""
    speed = jnp.hypot(scene.ego_past[-1, 3], scene.ego_past[-1, 4]).astype(jnp.float32)
    return stopping_plan(scene.paths, scene.paths_valid, speed, steps=cfg.scene.future_steps,
                         decel=cfg.planner.fallback_decel, spacing=cfg.planner.path_spacing,
                         dt=cfg.scene.dt, path_index=path_index)


def _guarded(plan, usable, valid, scene: Scene, *, cfg: Config, path_index=None
             ) -> PlannerResult:
    """Use `plan` (80, 3) where `usable` and finite, else the safe plan; valid () bool
    additionally requires both."""
    usable = usable & jnp.all(jnp.isfinite(plan))
    fallback = safe_plan(scene, cfg=cfg, path_index=path_index)
    return PlannerResult(plan=jnp.where(usable, plan, fallback), valid=valid & usable)


def _tree_planner(*, cfg: Config, prune: bool, weights=None) -> PlannerFn:
    def planner(params, inputs: PlannerInput, key) -> PlannerResult:
        out = dtpp_plan(params, inputs.scene, cfg=cfg, key=key, prune=prune,
                        weights_override=weights, previous_plan=inputs.previous_plan,
                        previous_valid=inputs.previous_valid)
        # Without a complete leaf (the tree would stop dead at its best node's end), brake
        # along the best node's path; without any node, along the best path.
        tree = out.tree
        node_path = jnp.where(jnp.any(tree.kept_valid),
                              tree.first_stage.path_index[tree.best_first_stage], 0)
        return _guarded(out.plan, tree.plan_complete, tree.plan_complete, inputs.scene,
                        cfg=cfg, path_index=node_path)

    return planner


def _constant_velocity(*, cfg: Config) -> PlannerFn:
    def planner(params, inputs: PlannerInput, key) -> PlannerResult:
        del params, key
        return PlannerResult(plan=constant_velocity_plan(inputs.scene, cfg=cfg),
                             valid=jnp.bool_(True))

    return planner


def _idm(*, cfg: Config) -> PlannerFn:
    def planner(params, inputs: PlannerInput, key) -> PlannerResult:
        del params, key
        plan, usable = baselines.idm_plan(inputs.scene, cfg=cfg, baseline=cfg.baselines)
        return _guarded(plan, usable, usable, inputs.scene, cfg=cfg)

    return planner


def _pdm_closed(*, cfg: Config) -> PlannerFn:
    def planner(params, inputs: PlannerInput, key) -> PlannerResult:
        del params, key
        out = baselines.pdm_closed_plan(inputs.scene, cfg=cfg, baseline=cfg.baselines)
        return _guarded(out.plan, out.valid, out.valid, inputs.scene, cfg=cfg)

    return planner


def _log_replay(*, cfg: Config) -> PlannerFn:
    del cfg

    def planner(params, inputs: PlannerInput, key) -> PlannerResult:
        del params, key
        return PlannerResult(plan=jnp.asarray(inputs.expert, jnp.float32),
                             valid=jnp.all(inputs.expert_valid))

    return planner


def make_planner(name: str, *, cfg: Config) -> PlannerFn:
    """The planner called `name` (one of PLANNERS) for `cfg`: fn(params, inputs, key).

    Pure and unbatched: vmap over PlannerInput (and keys), jit at the call site.
    Raises ValueError for an unknown name, listing PLANNERS.
    """
    builders = {
        "dtpp": lambda: _tree_planner(cfg=cfg, prune=True),
        "dtpp_no_prune": lambda: _tree_planner(cfg=cfg, prune=False),
        "tpp": lambda: _tree_planner(cfg=cfg, prune=False,
                                     weights=tpp_cost_weights(cfg=cfg.model)),
        "constant_velocity": lambda: _constant_velocity(cfg=cfg),
        "idm": lambda: _idm(cfg=cfg),
        "pdm_closed": lambda: _pdm_closed(cfg=cfg),
        "log_replay": lambda: _log_replay(cfg=cfg),
    }
    if name not in builders:
        raise ValueError(f"unknown planner {name!r}; expected one of: {', '.join(PLANNERS)}")
    return builders[name]()

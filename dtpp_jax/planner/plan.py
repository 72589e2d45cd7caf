"""plan(): Algorithm 1 of DTPP as one pure function of fixed-shape arrays.

encode once -> stage-1 branches (P paths x N1 speeds, 3 s) -> one decoder + cost call ->
masked top-k -> stage-2 children (full 8 s branches) -> one decoder + cost call ->
dynamic programming (planner.tree.expand_tree). The training step runs exactly this
expansion through `run_tree`. No jax.jit here: callers do
`jax.jit(jax.vmap(functools.partial(plan, cfg=cfg)))`.
"""
from __future__ import annotations

from typing import Any

import jax
from flax import struct

from dtpp_jax import model
from dtpp_jax.config import Config
from dtpp_jax.planner.tree import TreeOutput, expand_tree
from dtpp_jax.scene import Scene


@struct.dataclass
class StageAux:
    """What the model produced for one stage: predictions (M, A_pred, T, 3) agents'
    futures per branch (ego frame) and the CostOutput (cost, features, weights)."""

    predictions: Any
    cost: Any


@struct.dataclass
class PlanOutput:
    """One planning call.

    plan: (80, 3) x, y, heading of the chosen 8 s branch (ego frame, rear axle, 10 Hz).
    tree: planner.tree.TreeOutput (both stages' branches, masks, kept nodes, parents, scores,
      DP values, best node and child); tree.first_aux / tree.second_aux are StageAux.
    ego_plan_aux: (80, 3) the auxiliary ego head (trained, never used to plan).
    """

    plan: Any
    tree: TreeOutput
    ego_plan_aux: Any


def initial_state(scene: Scene) -> tuple[jax.Array, jax.Array]:
    """Ego speed v0 (m/s) and acceleration a0 (m/s^2) at t = 0 from the history."""
    return scene.ego_past[-1, 3], scene.ego_past[-1, 5]


def stage_scorer(params, encoding, scene: Scene, *, cfg: Config, dropout_key=None,
                 weights_override=None):
    """A planner.tree ScoreFn: (traj (M, T, 6), valid (M,)) -> (scores (M,), StageAux).

    Scores are -cost (finite for every branch; the tree masks invalid ones).
    """

    def score(traj, valid):
        predictions = model.decode(params, encoding, scene, traj, valid, cfg=cfg,
                                   dropout_key=dropout_key)
        cost = model.branch_cost(params, encoding, scene, traj, predictions, valid, cfg=cfg,
                                 weights_override=weights_override)
        return -cost.cost, StageAux(predictions=predictions, cost=cost)

    return score


def run_tree(params, scene: Scene, encoding, *, cfg: Config, key=None, dropout_key=None,
             prune: bool = True, weights_override=None, **tree_options) -> PlanOutput:
    """Expand, predict and score the two-stage tree of one scene with a given encoding.

    key: PRNG key for Gumbel-top-k child selection (cfg.planner.child_selection='gumbel').
    dropout_key: None for evaluation; a key turns the decoder's dropout on (training).
    prune: False keeps every stage-1 node (the "DTPP without pruning" ablation).
    weights_override: cost weights replacing the decoded ones (cost-weight studies).
    tree_options: passed to planner.tree.expand_tree (e.g. teacher forcing).
    """
    keys = (None, None) if dropout_key is None else tuple(jax.random.split(dropout_key))
    scorers = [stage_scorer(params, encoding, scene, cfg=cfg, dropout_key=k,
                            weights_override=weights_override) for k in keys]
    v0, a0 = initial_state(scene)
    out = expand_tree(scorers[0], scorers[1], scene.paths, scene.paths_valid, v0, a0,
                      scene.speed_limit, cfg=cfg.planner, key=key, prune=prune, **tree_options)
    return PlanOutput(plan=out.plan, tree=out,
                      ego_plan_aux=model.ego_head(params, encoding, cfg=cfg))


def plan(params, scene: Scene, *, cfg: Config, key=None, prune: bool = True,
         weights_override=None, previous_plan=None, previous_valid=None) -> PlanOutput:
    """Plan one scene: the chosen 8 s trajectory and the whole tree (see PlanOutput).

    params: model parameters (model.init_params or model.import_reference_state);
    scene: one Scene (vmap for batches); key: only for Gumbel child selection.
    previous_plan (80, 3) / previous_valid (): the last closed-loop plan in this ego frame,
    for the switching term (cfg.planner.switching_weight; planner.tree.expand_tree).
    """
    encoding = model.encode(params, scene, cfg=cfg)
    return run_tree(params, scene, encoding, cfg=cfg, key=key, prune=prune,
                    weights_override=weights_override, previous_plan=previous_plan,
                    previous_valid=previous_valid)

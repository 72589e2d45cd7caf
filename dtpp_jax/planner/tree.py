"""Tree expansion (Algorithm 1 without the model): stage 1, prune, stage 2, DP, plan.

The model enters only through two scoring functions, so the planner, the training step and
the tests share this one wiring:
  score_fn(traj (M, T, 6) f32, valid (M,) bool) -> (scores (M,) f32, aux pytree)
(higher is better; scores of invalid branches are ignored).
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from dtpp_jax.config import PlannerConfig
from dtpp_jax.planner.branches import Branches, first_stage_branches, second_stage_candidates
from dtpp_jax.planner.dp import NO_CHILD, tree_dp
from dtpp_jax.planner.sampler import num_steps_for
from dtpp_jax.planner.selection import force_keep as force_keep_node
from dtpp_jax.planner.selection import masked_top_k, select_children

ScoreFn = Callable[[jax.Array, jax.Array], tuple[jax.Array, Any]]


def second_stage_branches(paths: jax.Array, paths_valid: jax.Array, parents: jax.Array,
                          parents_valid: jax.Array, speed_limit: Any, *, cfg: PlannerConfig,
                          key: jax.Array | None = None) -> Branches:
    """Stage-2 branches: the candidate pool of every kept node, cut to cfg.max_branches.

    Args:
      paths: (P, S, 4) f32; paths_valid: (P, S) bool.
      parents: (K, 30, 6) f32 kept stage-1 nodes; parents_valid: (K,) bool.
      speed_limit: () m/s; key: PRNG key for cfg.child_selection == 'gumbel'.
    Returns: Branches with traj (M, 80, 6) full 8 s branches, valid (M,), parent (M,) int32
      index into the K nodes (meaningful where valid). See `select_children` for the rule.
    """
    pool = second_stage_candidates(paths, paths_valid, parents, parents_valid, speed_limit,
                                   cfg=cfg)
    return select_children(pool, cfg=cfg, key=key)


@struct.dataclass
class TreeOutput:
    """One expanded and solved tree (M1 = P * N1 stage-1 nodes, K kept, M stage-2 leaves).

    Fields:
      first_stage: Branches, traj (M1, 30, 6).
      first_scores: (M1,) f32 stage-1 scores; first_aux: pytree from score_stage1_fn.
      kept_index: (K,) int32 stage-1 rows kept by masked top-k (best first; a node
        kept by force_keep takes the last slot).
      kept_valid: (K,) bool.
      second_stage: Branches, traj (M, 80, 6), parent indexes the K kept nodes.
      second_scores: (M,) f32; second_aux: pytree from score_stage2_fn.
      node_values: (K,) f32 DP values (0 where node_valid is False); node_valid: (K,) bool.
      best_node: () int32 index into the K kept nodes; best_first_stage: () int32 stage-1 row.
      best_child: () int32 stage-2 row, NO_CHILD (-1) if the tree has no valid leaf.
      plan: (80, 3) f32 (x, y, yaw) at t = 0.1 .. 8.0 s, the best child's; without any
        leaf, the best node's 3 s followed by its last pose held (plan_complete False).
      plan_complete: () bool, the plan is a full 8 s tree branch.
    """

    first_stage: Branches
    first_scores: Any
    first_aux: Any
    kept_index: Any
    kept_valid: Any
    second_stage: Branches
    second_scores: Any
    second_aux: Any
    node_values: Any
    node_valid: Any
    best_node: Any
    best_first_stage: Any
    best_child: Any
    plan: Any
    plan_complete: Any


def expand_tree(score_stage1_fn: ScoreFn, score_stage2_fn: ScoreFn, paths: jax.Array,
                paths_valid: jax.Array, v0: Any, a0: Any, speed_limit: Any, *,
                cfg: PlannerConfig, key: jax.Array | None = None, prune: bool = True,
                first: Branches | None = None,
                force_keep: tuple[Any, Any] | None = None,
                previous_plan: Any = None, previous_valid: Any = None) -> TreeOutput:
    """Build, score and solve the two-stage tree of one scene (vmap over scenes).

    Args:
      score_stage1_fn, score_stage2_fn: ScoreFn (see module docstring).
      paths: (P, S, 4) f32 [x, y, yaw, curvature]; paths_valid: (P, S) bool prefixes.
      v0, a0: () ego speed (m/s) and acceleration (m/s^2) at t = 0; speed_limit: () m/s.
      key: PRNG key for cfg.child_selection == 'gumbel'.
      prune: keep the top cfg.keep_nodes stage-1 nodes; False keeps all M1 (ablation).
      first: stage-1 Branches already computed by `first_stage_branches` from the same
        inputs (the training step finds its label first); None computes them.
      force_keep: (node () int32 stage-1 row, enabled () bool): teacher forcing; when
        enabled the node is kept (in the last kept slot if top-k missed it).
      previous_plan: (80, 3) the last step's plan in this step's ego frame (closed loop),
        previous_valid: () bool. With cfg.switching_weight > 0 every branch's score loses
        switching_weight x its mean distance (m) to that plan (`switching_penalty`) before
        pruning and the DP; the returned scores are the penalised ones.
    Returns: TreeOutput.
    """
    if first is None:
        first = first_stage_branches(paths, paths_valid, v0, a0, speed_limit, cfg=cfg)
    first_scores, first_aux = score_stage1_fn(first.traj, first.valid)
    switching = previous_plan is not None and cfg.switching_weight > 0.0
    if switching:
        first_scores = first_scores - cfg.switching_weight * switching_penalty(
            first.traj, previous_plan, previous_valid)
    num_kept = cfg.keep_nodes if prune else first.valid.shape[0]
    kept_index, kept_valid = masked_top_k(first_scores, first.valid, num_kept)
    if force_keep is not None:
        kept_index, kept_valid = force_keep_node(kept_index, kept_valid, *force_keep,
                                                 first.valid)
    second = second_stage_branches(paths, paths_valid, first.traj[kept_index], kept_valid,
                                   speed_limit, cfg=cfg, key=key)
    second_scores, second_aux = score_stage2_fn(second.traj, second.valid)
    if switching:
        second_scores = second_scores - cfg.switching_weight * switching_penalty(
            second.traj, previous_plan, previous_valid)
    choice = tree_dp(first_scores[kept_index], kept_valid, second_scores, second.valid,
                     second.parent)
    best_first_stage = kept_index[choice.best_node]
    plan = _plan(first.traj[best_first_stage], second.traj, choice.best_child,
                 cfg=cfg)
    return TreeOutput(
        first_stage=first, first_scores=first_scores, first_aux=first_aux,
        kept_index=kept_index, kept_valid=kept_valid, second_stage=second,
        second_scores=second_scores, second_aux=second_aux, node_values=choice.node_values,
        node_valid=choice.node_valid, best_node=choice.best_node,
        best_first_stage=best_first_stage, best_child=choice.best_child, plan=plan,
        plan_complete=choice.best_child != NO_CHILD)


def switching_penalty(traj: jax.Array, previous_plan: Any, previous_valid: Any) -> jax.Array:
    """(M,) m: mean distance of each branch (M, T, 6) at t = 0.1 .. T/10 s to the previous
    step's plan (80, 3), which is one step older: its pose k + 1 is due at this branch's
    pose k. 0 where previous_valid () is False."""
    steps = min(traj.shape[1], previous_plan.shape[0] - 1)
    due = jnp.asarray(previous_plan, jnp.float32)[1:steps + 1, :2]
    gap = jnp.linalg.norm(traj[:, :steps, :2] - due[None], axis=-1)
    return jnp.where(previous_valid, jnp.mean(gap, axis=-1), 0.0)


def _plan(node_traj: jax.Array, leaves: jax.Array, best_child: jax.Array, *,
          cfg: PlannerConfig) -> jax.Array:
    """(80, 3) (x, y, yaw) of the best leaf, or the node's 3 s then its last pose held.

    Args: node_traj (30, 6); leaves (M, 80, 6); best_child () int32 or NO_CHILD.
    """
    held = num_steps_for(cfg.horizon) - node_traj.shape[0]
    fallback = jnp.concatenate(
        [node_traj[:, :3], jnp.broadcast_to(node_traj[-1:, :3], (held, 3))], axis=0)
    leaf = leaves[jnp.maximum(best_child, 0), :, :3]
    return jnp.where(best_child != NO_CHILD, leaf, fallback)

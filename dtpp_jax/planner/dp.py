"""Dynamic programming over the two-stage tree: pick the first-stage node, then its child."""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

NO_CHILD = -1


class TreeChoice(NamedTuple):
    """Result of `tree_dp` (shapes for one tree).

    best_node: () int32 index into the K kept nodes.
    best_child: () int32 index into the M stage-2 branches; NO_CHILD if the chosen node has
      no valid child (only when no valid node has one).
    node_values: (K,) f32 score_3s(node) + max over valid children score_8s(child); finite,
      0 where node_valid is False (differentiable w.r.t. both score vectors).
    node_valid: (K,) bool, the node is valid and has at least one valid child.
    """

    best_node: Any
    best_child: Any
    node_values: Any
    node_valid: Any


def tree_dp(first_scores: jax.Array, first_valid: jax.Array, second_scores: jax.Array,
            second_valid: jax.Array, parent: jax.Array) -> TreeChoice:
    """Best first-stage node = argmax over nodes of score_3s + best child score_8s.

    Rule: only valid nodes with at least one valid child compete; if no valid node has a
    child, the best valid node by its own score is chosen and best_child = NO_CHILD. Ties
    go to the lower index. -inf is used only inside the argmaxes.
    Args:
      first_scores: (K,) f32 stage-1 (3 s) scores of the kept nodes; first_valid (K,) bool.
      second_scores: (M,) f32 stage-2 (8 s) scores; second_valid (M,) bool.
      parent: (M,) int32 index into the K nodes of each stage-2 branch.
    Returns: TreeChoice.
    """
    first_scores, second_scores = jnp.asarray(first_scores), jnp.asarray(second_scores)
    first_valid, second_valid = jnp.asarray(first_valid, bool), jnp.asarray(second_valid, bool)
    parent = jnp.asarray(parent)
    num_nodes = first_scores.shape[0] if first_scores.ndim == 1 else -1
    if first_valid.shape != (num_nodes,) or second_valid.shape != second_scores.shape or \
            parent.shape != second_scores.shape or second_scores.ndim != 1:
        raise ValueError(f"tree_dp: first {first_scores.shape}/{first_valid.shape}, second "
                         f"{second_scores.shape}/{second_valid.shape}, parent {parent.shape};"
                         " expected (K,), (K,), (M,), (M,), (M,)")
    with jax.named_scope("tree_dp"):
        is_child = (parent[None, :] == jnp.arange(num_nodes)[:, None]) & second_valid[None, :]
        has_child = jnp.any(is_child, axis=1)
        child_scores = jnp.where(is_child, second_scores[None, :], -jnp.inf)
        best_child_score = jnp.where(has_child, jnp.max(child_scores, axis=1), 0.0)
        node_valid = first_valid & has_child
        node_values = jnp.where(node_valid, first_scores + best_child_score, 0.0)
        any_complete = jnp.any(node_valid)
        best_complete = _masked_argmax(node_values, node_valid)
        best_alone = _masked_argmax(first_scores, first_valid)
        best_node = jnp.where(any_complete, best_complete, best_alone)
        best_child = jnp.where(node_valid[best_node],
                               _masked_argmax(second_scores, is_child[best_node]), NO_CHILD)
    return TreeChoice(best_node=best_node, best_child=best_child.astype(jnp.int32),
                      node_values=node_values, node_valid=node_valid)


def _masked_argmax(values: jax.Array, mask: jax.Array) -> jax.Array:
    """Index of the largest value where mask (first on ties; 0 if mask is empty)."""
    return jnp.argmax(jnp.where(mask, values, -jnp.inf)).astype(jnp.int32)

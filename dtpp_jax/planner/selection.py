"""Fixed-size selection: masked top-k pruning of nodes and the stage-2 child budget."""
from __future__ import annotations


import jax
import jax.numpy as jnp
from jax import lax

from dtpp_jax.config import PlannerConfig
from dtpp_jax.planner.branches import Branches


def masked_top_k(scores: jax.Array, valid: jax.Array, k: int) -> tuple[jax.Array, jax.Array]:
    """The k best valid entries, best first.

    Valid entries always rank above invalid ones; among valid ones higher scores first,
    ties by lower index; a NaN score ranks as -inf. With fewer than k valid entries the
    extra slots hold invalid entries (or index 0 past the end) and are marked invalid.
    Indices carry no gradient (scores are stop_gradient-ed for ranking); gather
    scores[indices] to differentiate through the kept scores.
    Args: scores (M,) f32; valid (M,) bool; k static int >= 1 (may exceed M).
    Returns: indices (k,) int32, kept_valid (k,) bool.
    """
    scores, valid = jnp.asarray(scores), jnp.asarray(valid, jnp.bool_)
    if scores.ndim != 1 or valid.shape != scores.shape:
        raise ValueError(f"masked_top_k: scores {scores.shape} and valid {valid.shape}, "
                         "expected (M,) and (M,)")
    if k < 1:
        raise ValueError(f"masked_top_k: k = {k}, expected >= 1")
    ranking = lax.stop_gradient(scores).astype(jnp.float32)
    ranking = jnp.where(jnp.isnan(ranking), -jnp.inf, ranking)
    count = scores.shape[0]
    invalid_first_key = (~valid).astype(jnp.int32)  # 0 for valid: sorts first
    _, _, order = lax.sort((invalid_first_key, -ranking, jnp.arange(count, dtype=jnp.int32)),
                           num_keys=2, is_stable=True)
    if k > count:
        order = jnp.concatenate([order, jnp.zeros((k - count,), jnp.int32)])
        slot_valid = jnp.arange(k) < count
    else:
        order, slot_valid = order[:k], jnp.ones((k,), jnp.bool_)
    return order, valid[order] & slot_valid


def spread_order(num: int) -> tuple[int, ...]:
    """A static visiting order of 0..num-1 that spreads out: middle, ends, then bisections.

    E.g. spread_order(5) = (2, 0, 4, 1, 3). Used to pick target speeds round-robin.
    """
    if num <= 0:
        return ()
    order = [num // 2]
    for end in (0, num - 1):
        if end not in order:
            order.append(end)
    intervals = [(0, num // 2), (num // 2, num - 1)]
    while len(order) < num:
        next_intervals = []
        for low, high in intervals:
            mid = (low + high) // 2
            if mid not in order:
                order.append(mid)
            if high - low > 1:
                next_intervals += [(low, mid), (mid, high)]
        intervals = next_intervals
    return tuple(order)


def select_children(pool: Branches, *, cfg: PlannerConfig,
                    key: jax.Array | None = None) -> Branches:
    """Choose at most cfg.max_branches valid children from a (K, C) candidate pool.

    cfg.child_selection == 'deterministic' (round-robin): every parent's valid children are
    ranked within the parent by a fixed order (target speeds in `spread_order`, i.e. middle
    speed, slowest, fastest, ...; for each speed the paths in order); then all parents'
    rank-0 children come first, then rank 1, ..., parents in kept order (best node first)
    within a rank. So every kept node with a child keeps one before any node gets a second.
    'gumbel': a uniform random subset of the valid children (Gumbel-top-k with `key`),
    best Gumbel value first.
    Args:
      pool: Branches with leading dims (K, C = P * N2) (see second_stage_candidates).
      key: PRNG key, required for 'gumbel'.
    Returns: Branches with leading dim M = cfg.max_branches; invalid slots have zero traj
      and valid False.
    """
    pool = jax.tree_util.tree_map(jnp.asarray, pool)
    valid = pool.valid.reshape(-1)
    if cfg.child_selection == "deterministic":
        priority = _round_robin_priority(pool.valid, cfg.second_stage_speeds)
        scores = -priority.astype(jnp.float32).reshape(-1)
    elif cfg.child_selection == "gumbel":
        if key is None:
            raise ValueError("select_children: child_selection='gumbel' needs a PRNG `key`")
        scores = jax.random.gumbel(key, valid.shape, jnp.float32)
    else:
        raise ValueError(f"cfg.child_selection = {cfg.child_selection!r}, expected "
                         "'deterministic' or 'gumbel'")
    chosen, chosen_valid = masked_top_k(scores, valid, cfg.max_branches)
    flat = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), pool)
    picked = jax.tree_util.tree_map(lambda x: x[chosen], flat)
    return picked.replace(traj=jnp.where(chosen_valid[:, None, None], picked.traj, 0.0),
                          valid=chosen_valid)


def _round_robin_priority(valid: jax.Array, num_speeds: int) -> jax.Array:
    """Priority (lower first) = rank within parent * K + parent.

    Args: valid (K, C = P * num_speeds) bool, path-major. Returns: (K, C) int32.
    """
    num_parents, num_children = valid.shape
    num_paths = num_children // num_speeds
    speed_rank = {speed: r for r, speed in enumerate(spread_order(num_speeds))}
    order_key = jnp.asarray([speed_rank[c % num_speeds] * num_paths + c // num_speeds
                             for c in range(num_children)], jnp.int32)
    earlier = order_key[None, :] < order_key[:, None]  # (C, C): [c, c'] = c' precedes c
    rank = jnp.sum((earlier[None] & valid[:, None, :]).astype(jnp.int32), axis=-1)
    parent = jnp.arange(num_parents, dtype=jnp.int32)[:, None]
    return rank * num_parents + parent


def force_keep(kept_index: jax.Array, kept_valid: jax.Array, node: jax.Array,
               enabled: jax.Array, nodes_valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Make sure stage-1 node `node` is among the kept ones (teacher forcing).

    If `enabled`, the node is valid and it is not kept yet, it replaces the last (worst)
    kept slot; otherwise nothing changes.
    Args: kept_index (K,) int32; kept_valid (K,) bool; node () int32 stage-1 row;
      enabled () bool; nodes_valid (M1,) bool stage-1 validity.
    Returns: kept_index (K,), kept_valid (K,).
    """
    node = jnp.asarray(node, jnp.int32)
    present = jnp.any((kept_index == node) & kept_valid)
    replace = jnp.asarray(enabled, jnp.bool_) & nodes_valid[node] & ~present
    last = kept_index.shape[0] - 1
    kept_index = kept_index.at[last].set(jnp.where(replace, node, kept_index[last]))
    kept_valid = kept_valid.at[last].set(kept_valid[last] | replace)
    return kept_index, kept_valid

"""Tree policy planner without the model: cubic velocity sampler, tree expansion with
masked top-k pruning, and dynamic programming (REFERENCE.md section 3)."""
from dtpp_jax.planner.branches import (
    NO_PARENT, Branches, first_stage_branches, nearest_path_points, second_stage_candidates)
from dtpp_jax.planner.dedup import dedup_endpoints
from dtpp_jax.planner.dp import NO_CHILD, TreeChoice, tree_dp
from dtpp_jax.planner.sampler import (
    PathProfile, arc_length, arc_length_to_index, cubic_speed_profile, exact_divide,
    gather_path, num_steps_for, profile_along_path, resolve_index, sample_along_path,
    target_speeds, within_dynamic_limits)
from dtpp_jax.planner.selection import (
    force_keep, masked_top_k, select_children, spread_order)
from dtpp_jax.planner.tree import TreeOutput, expand_tree, second_stage_branches

__all__ = [
    "NO_CHILD", "NO_PARENT", "Branches", "PathProfile", "TreeChoice", "TreeOutput",
    "arc_length", "arc_length_to_index", "cubic_speed_profile", "dedup_endpoints",
    "exact_divide", "expand_tree", "first_stage_branches", "force_keep", "gather_path",
    "masked_top_k", "nearest_path_points", "num_steps_for", "profile_along_path", "resolve_index",
    "sample_along_path", "second_stage_branches", "second_stage_candidates",
    "select_children", "spread_order", "target_speeds", "tree_dp", "within_dynamic_limits",
]

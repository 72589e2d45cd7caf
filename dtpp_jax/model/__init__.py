"""DTPP model: scene encoder, ego-conditioned decoder, learned cost (single scene, unbatched).

    params = init_params(key, cfg)            # or import_reference_state(state)
    enc = encode(params, scene, cfg=cfg)      # tokens (N, D), token_valid (N,)
    pred = decode(params, enc, scene, tree, branch_valid, cfg=cfg)   # (M, A_pred, T, 3)
    out = branch_cost(params, enc, scene, tree, pred, branch_valid, cfg=cfg)  # scores (M,)

The heavy arithmetic runs through the kernel set cfg.model.kernels selects
(dtpp_jax.model.kernels: 'reference' plain jnp, 'xla_cpu' tuned reverse rules, 'auto').
"""
from dtpp_jax.model.api import (CostOutput, Encoding, TreeScores, branch_cost, branch_validity,
                                count_params, decode, decode_intermediates, ego_head, encode,
                                encode_intermediates, init_params, score_tree)
from dtpp_jax.model.cost import (EGO_FEATURE_NAMES, collision_feature, cost_from_features,
                                 ego_features, num_cost_weights)
from dtpp_jax.model.reference_import import import_reference_state

__all__ = [
    "CostOutput", "EGO_FEATURE_NAMES", "Encoding", "TreeScores", "branch_cost",
    "branch_validity", "collision_feature", "cost_from_features", "count_params", "decode",
    "decode_intermediates", "ego_features", "ego_head", "encode", "encode_intermediates",
    "import_reference_state", "init_params", "num_cost_weights", "score_tree",
]

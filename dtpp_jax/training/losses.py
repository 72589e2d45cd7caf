"""Training losses: prediction on the truth-closest branch, IRL cross-entropy, auxiliaries.

All functions are for one scene (vmap over the batch). Shapes: M branches, A agents,
T steps of the stage (30 or 80), all in the ego frame (metres, radians).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from dtpp_jax.geometry import wrap_angle_atan2


@struct.dataclass
class BranchLabel:
    """The branch closest to the recorded ego future at the stage's last step.

    index: () int32 branch index; valid: () bool, False when no valid branch ends within
    the label distance (the sample is then masked out of prediction and IRL losses);
    distance: () f32 metres from that branch's end point to the truth (inf when none).
    """

    index: jax.Array
    valid: jax.Array
    distance: jax.Array


def closest_branch(branches: jax.Array, branch_valid: jax.Array, ego_future: jax.Array,
                   ego_future_valid: jax.Array, *, max_distance: float) -> BranchLabel:
    """Label = valid branch whose end point (x, y) is closest to the truth at the same step.

    branches: (M, T, >=2) ego trajectories; branch_valid: (M,) bool;
    ego_future: (>=T, >=2) truth; ego_future_valid: (>=T,) bool.
    """
    last = branches.shape[1] - 1
    distance = jnp.linalg.norm(branches[:, last, :2] - ego_future[None, last, :2], axis=-1)
    distance = jnp.where(branch_valid, distance, jnp.inf)
    index = jnp.argmin(distance).astype(jnp.int32)
    best = distance[index]
    valid = ego_future_valid[last] & (best <= max_distance)
    return BranchLabel(index=index, valid=valid, distance=best)


def smooth_l1(error: jax.Array, beta: float) -> jax.Array:
    """Elementwise Huber-style smooth L1 (PyTorch's definition)."""
    abs_error = jnp.abs(error)
    return jnp.where(abs_error < beta, 0.5 * error**2 / beta, abs_error - 0.5 * beta)


def trajectory_smooth_l1(prediction: jax.Array, truth: jax.Array, valid: jax.Array, *,
                         beta: float, wrap_heading: bool = True) -> jax.Array:
    """Smooth L1 over (x, y, heading), summed over coordinates (and any leading axes such
    as agents) and averaged over the T time steps: the reference's reduction, which keeps
    the prediction term on the scale of the IRL term.

    prediction, truth: (..., T, 3); valid: (..., T) bool (masked entries contribute 0).
    wrap_heading: wrap heading errors to (-pi, pi] (the reference does not).
    """
    error = prediction - truth
    if wrap_heading:
        error = error.at[..., 2].set(wrap_angle_atan2(error[..., 2]))
    terms = jnp.where(valid[..., None], smooth_l1(error, beta), 0.0)
    return jnp.sum(terms) / prediction.shape[-2]


def prediction_loss(predictions: jax.Array, label: BranchLabel, agents_future: jax.Array,
                    agents_future_valid: jax.Array, *, beta: float,
                    wrap_heading: bool = True) -> jax.Array:
    """Smooth L1 of the agents' futures predicted for the label branch (sum over agents and
    coordinates, mean over the stage's T steps).

    predictions: (M, A_pred, T, 3); agents_future: (A, >=T, 3); agents_future_valid: (A, >=T).
    """
    num_agents, steps = predictions.shape[1], predictions.shape[2]
    predicted = predictions[label.index]
    return trajectory_smooth_l1(predicted, agents_future[:num_agents, :steps],
                                agents_future_valid[:num_agents, :steps], beta=beta,
                                wrap_heading=wrap_heading)


def irl_cross_entropy(scores: jax.Array, branch_valid: jax.Array, label: BranchLabel, *,
                      masked_logit: float) -> jax.Array:
    """Max-entropy IRL loss: -log softmax(scores)[label] over the valid branches.

    scores: (M,) (higher is better); invalid branches get a finite `masked_logit` so the
    softmax stays NaN-free.
    """
    logits = jnp.where(branch_valid, scores, masked_logit)
    return jax.nn.logsumexp(logits) - logits[label.index]


def cost_weight_penalty(weights: jax.Array) -> jax.Array:
    """Mean squared cost weights (keeps the learned weights from drifting)."""
    return jnp.mean(jnp.square(weights))

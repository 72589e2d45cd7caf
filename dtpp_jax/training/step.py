"""The one differentiable training step: encode, expand both stages with masked top-k,
decode, score, the prediction + IRL + auxiliary losses, and the optax update.

`make_train_step` returns a pure function; the caller wraps it in one `jax.jit`.
Gradients flow through branch scores and predictions, never through top-k indices.
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from dtpp_jax import model
from dtpp_jax.config import Config
from dtpp_jax.masked import masked_mean
from dtpp_jax.planner.branches import first_stage_branches
from dtpp_jax.planner.plan import PlanOutput, initial_state, run_tree
from dtpp_jax.scene import Sample
from dtpp_jax.training import losses


@struct.dataclass
class SampleLosses:
    """Per-sample loss terms and diagnostics (all () arrays)."""

    total: Any
    stage1_prediction: Any
    stage1_irl: Any
    stage2_prediction: Any
    stage2_irl: Any
    aux: Any
    aux_3s: Any
    weight_penalty: Any
    stage1_label_valid: Any
    stage2_label_valid: Any
    stage1_irl_correct: Any
    stage2_irl_correct: Any
    plan_ade: Any
    plan_fde: Any
    plan_ade_3s: Any
    plan_fde_3s: Any
    prediction_ade: Any
    prediction_fde: Any
    prediction_ade_3s: Any
    prediction_fde_3s: Any
    plan_is_closest: Any


def _stage_terms(predictions, scores, valid, label: losses.BranchLabel, sample: Sample, *,
                 cfg: Config) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Prediction loss, IRL loss and whether the best-scored branch is the label."""
    lc = cfg.loss
    prediction = losses.prediction_loss(predictions, label, sample.truth.agents_future,
                                        sample.truth.agents_future_valid,
                                        beta=lc.smooth_l1_beta, wrap_heading=lc.wrap_heading)
    irl = losses.irl_cross_entropy(scores, valid, label, masked_logit=lc.masked_logit)
    best = jnp.argmax(jnp.where(valid, scores, -jnp.inf))
    return prediction, irl, (best == label.index) & label.valid


def sample_losses(params, sample: Sample, *, cfg: Config, dropout_key=None, key=None,
                  teacher_forcing=False,
                  weights_override=None) -> tuple[SampleLosses, PlanOutput]:
    """Losses of one sample through the full two-stage expansion.

    teacher_forcing: () bool; keeps the truth-closest stage-1 node among the K kept nodes.
    weights_override: (W,) cost weights replacing the decoded ones (cost-weight studies).
    Samples whose tree has no candidate within cfg.loss.max_label_distance of the truth
    keep their auxiliary loss but are masked out of prediction and IRL terms.
    """
    lc, scene, truth = cfg.loss, sample.scene, sample.truth
    enc_key, tree_key = (None, None) if dropout_key is None else jax.random.split(dropout_key)
    encoding = model.encode(params, scene, cfg=cfg, dropout_key=enc_key)
    # Stage-1 candidates depend only on the scene, so the label can be found before scoring.
    v0, a0 = initial_state(scene)
    first = first_stage_branches(scene.paths, scene.paths_valid, v0, a0, scene.speed_limit,
                                 cfg=cfg.planner)
    label1 = losses.closest_branch(first.traj, first.valid, truth.ego_future,
                                   truth.ego_future_valid, max_distance=lc.max_label_distance[0])
    force = (label1.index, label1.valid & teacher_forcing)
    out = run_tree(params, scene, encoding, cfg=cfg, key=key, dropout_key=tree_key,
                   first=first, force_keep=force, weights_override=weights_override)
    t = out.tree
    label2 = losses.closest_branch(t.second_stage.traj, t.second_stage.valid,
                                   truth.ego_future, truth.ego_future_valid,
                                   max_distance=lc.max_label_distance[1])
    pred1, irl1, correct1 = _stage_terms(t.first_aux.predictions, t.first_scores,
                                         t.first_stage.valid, label1, sample, cfg=cfg)
    pred2, irl2, correct2 = _stage_terms(t.second_aux.predictions, t.second_scores,
                                         t.second_stage.valid, label2, sample, cfg=cfg)
    short = t.first_stage.traj.shape[1]
    aux1, aux2 = (losses.trajectory_smooth_l1(out.ego_plan_aux[:n], truth.ego_future[:n],
                                              truth.ego_future_valid[:n], beta=lc.smooth_l1_beta,
                                              wrap_heading=lc.wrap_heading)
                  for n in (short, truth.ego_future.shape[0]))
    penalty = losses.cost_weight_penalty(t.first_aux.cost.weights)
    # Per stage (the reference's calc_loss): prediction + IRL on the label branch, the
    # auxiliary ego head over the stage's horizon, the cost-weight penalty.
    stage1 = (jnp.where(label1.valid, pred1 + lc.irl_weight * irl1, 0.0)
              + lc.aux_weight * aux1 + lc.cost_weight_reg * penalty)
    stage2 = (jnp.where(label2.valid, pred2 + lc.irl_weight * irl2, 0.0)
              + lc.aux_weight * aux2 + lc.cost_weight_reg * penalty)

    plan_error = jnp.linalg.norm(out.plan[:, :2] - truth.ego_future[:, :2], axis=-1)
    best_child = jnp.maximum(t.best_child, 0)
    predicted = t.second_aux.predictions[best_child]
    num_agents = predicted.shape[0]
    agent_error = jnp.linalg.norm(predicted[..., :2] - truth.agents_future[:num_agents, :, :2],
                                  axis=-1)
    agent_valid = truth.agents_future_valid[:num_agents]
    k3 = short - 1
    metrics = SampleLosses(
        total=stage1 + lc.stage2_weight * stage2,
        stage1_prediction=pred1, stage1_irl=irl1, stage2_prediction=pred2, stage2_irl=irl2,
        aux=aux2, aux_3s=aux1, weight_penalty=penalty,
        stage1_label_valid=label1.valid, stage2_label_valid=label2.valid,
        stage1_irl_correct=correct1, stage2_irl_correct=correct2,
        plan_ade=masked_mean(plan_error, truth.ego_future_valid),
        plan_fde=plan_error[-1],
        plan_ade_3s=masked_mean(plan_error[:k3 + 1], truth.ego_future_valid[:k3 + 1]),
        plan_fde_3s=plan_error[k3],
        prediction_ade=masked_mean(agent_error, agent_valid),
        prediction_fde=masked_mean(agent_error[:, -1], agent_valid[:, -1]),
        prediction_ade_3s=masked_mean(agent_error[:, :k3 + 1], agent_valid[:, :k3 + 1]),
        prediction_fde_3s=masked_mean(agent_error[:, k3], agent_valid[:, k3]),
        plan_is_closest=(t.best_child == label2.index) & label2.valid,
    )
    return metrics, out


def batch_metrics(per_sample: SampleLosses) -> dict[str, jax.Array]:
    """Batch means; label-dependent terms average over samples with a valid label."""
    mean = lambda x: jnp.mean(x.astype(jnp.float32))  # noqa: E731

    def over(x, mask):
        return masked_mean(x.astype(jnp.float32), mask)

    v1, v2 = per_sample.stage1_label_valid, per_sample.stage2_label_valid
    return {
        "loss": mean(per_sample.total),
        "stage1/prediction": over(per_sample.stage1_prediction, v1),
        "stage1/irl": over(per_sample.stage1_irl, v1),
        "stage1/irl_accuracy": over(per_sample.stage1_irl_correct, v1),
        "stage2/prediction": over(per_sample.stage2_prediction, v2),
        "stage2/irl": over(per_sample.stage2_irl, v2),
        "stage2/irl_accuracy": over(per_sample.stage2_irl_correct, v2),
        "aux": mean(per_sample.aux),
        "weight_penalty": mean(per_sample.weight_penalty),
        "label_valid/stage1": mean(v1),
        "label_valid/stage2": mean(v2),
        "masked_samples": jnp.sum(~v2).astype(jnp.float32),
        "plan/ade": mean(per_sample.plan_ade),
        "plan/fde": mean(per_sample.plan_fde),
        "plan/ade_3s": mean(per_sample.plan_ade_3s),
        "plan/fde_3s": mean(per_sample.plan_fde_3s),
        "prediction/ade": mean(per_sample.prediction_ade),
        "prediction/fde": mean(per_sample.prediction_fde),
        "prediction/ade_3s": mean(per_sample.prediction_ade_3s),
        "prediction/fde_3s": mean(per_sample.prediction_fde_3s),
        "plan/closest_selected": over(per_sample.plan_is_closest, v2),
    }


def dropout_keys(key: jax.Array, count: int) -> jax.Array:
    """`count` dropout keys of the 'rbg' PRNG derived from a (threefry) key.

    Each dropout site draws two seed words from its key (dtpp_jax.model.dropout hashes the
    mask from them); rbg keys make flax's per-site key folding cheap. Deterministic in `key`.
    """
    keys = jax.random.split(key, 2 * count)
    if jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key):
        keys = jax.random.key_data(keys)
    data = keys.reshape(count, 4).astype(jnp.uint32)
    return jax.vmap(lambda d: jax.random.wrap_key_data(d, impl="rbg"))(data)


def batch_loss(params, batch: Sample, key, *, cfg: Config, train: bool = True,
               teacher_forcing=False) -> tuple[jax.Array, dict]:
    """Mean loss over a batch (leading axis B) and its metrics dict."""
    size = batch.scene.ego_past.shape[0]
    dropout_keys_ = dropout_keys(jax.random.fold_in(key, 0), size)
    tree_keys = jax.random.split(jax.random.fold_in(key, 1), size)

    def one(sample, dropout_key, tree_key):
        return sample_losses(params, sample, cfg=cfg, dropout_key=dropout_key if train else None,
                             key=tree_key, teacher_forcing=teacher_forcing)[0]

    per_sample = jax.vmap(one)(batch, dropout_keys_, tree_keys)
    metrics = batch_metrics(per_sample)
    return metrics["loss"], metrics


def optimizer_step(opt_state) -> jax.Array:
    """The number of updates applied so far (the first `count` field of the state)."""
    counts = optax.tree_utils.tree_get_all_with_path(opt_state, "count")
    if not counts:
        raise ValueError("optimizer state has no 'count' field; use training.optim.make_optimizer")
    return counts[0][1]


TrainStep = Callable[[Any, Any, Sample, jax.Array], tuple[Any, Any, dict]]


def make_train_step(cfg: Config, optimizer: optax.GradientTransformation) -> TrainStep:
    """(params, opt_state, batch, key) -> (params, opt_state, metrics), one pure function.

    Teacher forcing (the truth-closest stage-1 node always kept) is on for the first
    cfg.loss.teacher_forcing_steps optimizer steps, read from the optimizer state's count.
    """

    def step(params, opt_state, batch: Sample, key):
        forcing = (optimizer_step(opt_state) < cfg.loss.teacher_forcing_steps
                   if cfg.loss.teacher_forcing_steps > 0 else False)
        grad_fn = jax.value_and_grad(batch_loss, has_aux=True)
        (_, metrics), grads = grad_fn(params, batch, key, cfg=cfg, train=True,
                                      teacher_forcing=forcing)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        grads_f32 = jax.tree.map(lambda x: x.astype(jnp.float32), grads)  # bf16 leaves sum in f32
        metrics = dict(metrics, grad_norm=optax.tree.norm(grads_f32))
        return params, opt_state, metrics

    return step


def make_eval_step(cfg: Config) -> Callable[[Any, Sample, jax.Array], dict]:
    """(params, batch, key) -> metrics without dropout or teacher forcing."""

    def evaluate(params, batch: Sample, key):
        return batch_loss(params, batch, key, cfg=cfg, train=False)[1]

    return evaluate

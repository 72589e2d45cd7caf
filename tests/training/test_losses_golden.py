"""The loss definitions reproduce the original's per-stage losses on the golden scene."""
import jax.numpy as jnp
import numpy as np

import configs
from dtpp_jax import model
from dtpp_jax.data.nuplan import load_nuplan_npz
from dtpp_jax.training import losses
from shared_data import GOLDEN, NUPLAN_DIR, require


def test_stage_losses_match_the_reference(golden_model):
    cfg = configs.load("reference")
    lc = cfg.loss
    params = model.import_reference_state(str(require(GOLDEN / "reference_model_b1.npz")), cfg=cfg)
    record = load_nuplan_npz(require(NUPLAN_DIR / "us-ma-boston_e965b4e6be5f50ac.npz"),
                             build_paths=False)
    scene, truth = record.sample.scene, record.sample.truth
    encoding = model.encode(params, scene, cfg=cfg)
    aux = model.ego_head(params, encoding, cfg=cfg)
    # The file's candidates are sorted by end-point distance to the truth: the label is 0.
    label = losses.BranchLabel(index=jnp.int32(0), valid=jnp.bool_(True), distance=jnp.float32(0))
    totals = []
    for stage, steps, key in ((1, 30, "first"), (2, 80, "second")):
        tree = golden_model[f"input/{key}_stage_ego_trajectory"][0]
        out = model.score_tree(params, cfg, scene, tree, steps, encoding=encoding)
        prediction = losses.prediction_loss(out.predictions, label, truth.agents_future,
                                            truth.agents_future_valid, beta=lc.smooth_l1_beta,
                                            wrap_heading=lc.wrap_heading)
        irl = losses.irl_cross_entropy(out.scores, out.branch_valid, label,
                                       masked_logit=lc.masked_logit)
        ego = losses.trajectory_smooth_l1(aux[:steps], truth.ego_future[:steps],
                                          truth.ego_future_valid[:steps], beta=lc.smooth_l1_beta,
                                          wrap_heading=lc.wrap_heading)
        total = (prediction + lc.irl_weight * irl + lc.aux_weight * ego
                 + lc.cost_weight_reg * losses.cost_weight_penalty(out.cost.weights))
        # Measured: |ours - reference| <= 2e-6 on 5.92 (stage 1) and 13.6 (stage 2).
        np.testing.assert_allclose(float(total), golden_model[f"output/stage{stage}/loss"],
                                   rtol=1e-5, err_msg=f"stage {stage}")
        totals.append(float(total))
    np.testing.assert_allclose(totals[0] + lc.stage2_weight * totals[1],
                               golden_model["output/loss_total"], rtol=1e-5)

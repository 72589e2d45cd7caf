"""Parity with the PyTorch reference (golden/reference_model_b1*.npz), reference config.

Tolerance rtol = atol = 1e-5 everywhere (golden README s.4: ~10x the float32 noise).
Measured max |ours - reference| on this machine (f32, XLA:CPU):
  encoding 1.7e-6, LSTM 1.2e-7, lane/crosswalk tokens 0, ego head 4.8e-7,
  stage-1 predictions (valid rows) 1.9e-6, stage-2 predictions 1.9e-6,
  scores 2.4e-7 / 9.5e-7, cost weights 1.8e-7, ego/latent/collision features <= 1.8e-7.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from model_helpers import golden_state, scene_from_golden

import configs
from shared_data import GOLDEN, require
from dtpp_jax import config as config_lib
from dtpp_jax import model

TOL = dict(rtol=1e-5, atol=1e-5)
STAGES = ((1, 30, "first"), (2, 80, "second"))


@pytest.fixture(scope="module")
def cfg():
    return configs.load("reference")


@pytest.fixture(scope="module")
def params(golden_model, cfg):
    return model.import_reference_state(golden_state(golden_model), cfg=cfg)


@pytest.fixture(scope="module")
def masked_golden():
    with np.load(require(GOLDEN / "reference_model_b1_masked.npz")) as data:
        return {k: data[k] for k in data.files}


@pytest.fixture(scope="module")
def run(cfg):
    """Jitted encode + score_tree per stage, compiled once per module."""
    encode = jax.jit(lambda p, s: model.encode_intermediates(p, s, cfg=cfg))
    score = {t: jax.jit(lambda p, s, e, tr, t=t: model.score_tree(p, cfg, s, tr, t, encoding=e))
             for _, t, _ in STAGES}

    def go(params, d):
        scene = scene_from_golden(d)
        encoding, inter = encode(params, scene)
        trees = {stage: d[f"input/{name}_stage_ego_trajectory"][0] for stage, _, name in STAGES}
        outs = {stage: score[t](params, scene, encoding, trees[stage]) for stage, t, _ in STAGES}
        return scene, encoding, inter, trees, outs

    return go


@pytest.fixture(scope="module")
def main_run(run, params, golden_model):
    return run(params, golden_model)


def close(ours, ref, what):
    err = float(np.max(np.abs(np.asarray(ours, np.float64) - ref))) if np.size(ref) else 0.0
    np.testing.assert_allclose(np.asarray(ours), ref, **TOL, err_msg=f"{what}: max err {err:.2e}")
    return err


def test_parameter_count(params, cfg):
    assert model.count_params(params) == 5_898_906
    assert model.count_params(params["params"]["encoder"]) == 4_052_224
    fresh = model.init_params(jax.random.PRNGKey(3), cfg)
    assert model.count_params(fresh) == 5_898_906
    assert (jax.tree_util.tree_structure(fresh) == jax.tree_util.tree_structure(params))


def test_encoder_parity(main_run, golden_model):
    _, encoding, inter, _, _ = main_run
    d = golden_model
    np.testing.assert_array_equal(~np.asarray(encoding.token_valid), d["output/encoder/mask"][0])
    assert encoding.tokens.shape == (236, 256)
    close(inter["ego_encoding"], d["inter/encoder/ego_encoding"][0], "ego LSTM")
    close(inter["agent_encodings"], d["inter/encoder/neighbor_encodings"][0], "agent LSTM")
    close(inter["lane_encoding"], d["inter/encoder/lane_encoding"][0], "lane tokens")
    close(inter["crosswalk_encoding"], d["inter/encoder/crosswalk_encoding"][0], "crosswalks")
    for layer in range(3):
        close(inter[f"fusion_layer{layer}_output"], d[f"inter/encoder/fusion_layer{layer}_output"][0],
              f"fusion layer {layer}")
    err = close(encoding.tokens, d["output/encoder/encoding"][0], "encoding")
    assert err < 5e-6, f"encoding max err {err:.2e} (measured 1.7e-6)"


def test_ego_head_parity(main_run, golden_model, params, cfg):
    encoding = main_run[1]
    plan = model.ego_head(params, encoding, cfg=cfg)
    assert plan.shape == (80, 3)
    close(plan, golden_model["output/stage1/ego_regularization"][0], "ego head")


@pytest.mark.parametrize("stage,steps", [(1, 30), (2, 80)])
def test_stage_parity(main_run, golden_model, stage, steps):
    d = golden_model
    out = main_run[4][stage]
    valid = np.asarray(out.branch_valid)
    ref_scores = d[f"output/stage{stage}/scores"][0]
    np.testing.assert_array_equal(np.isneginf(np.asarray(out.scores)), np.isneginf(ref_scores))
    assert valid.sum() == (10 if stage == 1 else 30)
    assert out.predictions.shape == (30, 10, steps, 3)
    # Rows of padded branches are fully masked: the reference averages every ego token there,
    # we average the branch's own; only valid rows are comparable (golden README s.3.2).
    err = close(out.predictions[valid], d[f"output/stage{stage}/agent_predictions"][0][valid, :, :steps],
                f"stage {stage} predictions")
    assert err < 5e-6, f"stage {stage} predictions max err {err:.2e} (measured 1.9e-6)"
    close(out.scores[valid], ref_scores[valid], f"stage {stage} scores")
    close(out.cost.weights, d[f"output/stage{stage}/cost_weights"][0], "cost weights")
    close(out.cost.ego_features, d[f"output/stage{stage}/ego_features"][0], "ego features")
    close(out.cost.latent_features[valid],
          d[f"output/stage{stage}/latent_interaction_features"][0][valid], "latent features")
    close(out.cost.collision_feature[valid], d[f"output/stage{stage}/collision_feature"][0][valid],
          "collision feature")
    assert np.all(np.isfinite(np.asarray(out.cost.cost)))
    assert float(out.cost.collision_weight) == 10.0


@pytest.mark.parametrize("stage,steps", [(1, 30), (2, 80)])
def test_decoder_intermediates(main_run, golden_model, params, cfg, stage, steps):
    scene, encoding, _, trees, outs = main_run
    d, valid = golden_model, np.asarray(outs[stage].branch_valid)
    tokens = steps // 10
    _, inter = jax.jit(lambda p, e, s, t, v: model.decode_intermediates(p, e, s, t, v, cfg=cfg))(
        params, encoding, scene, trees[stage][:, :steps], outs[stage].branch_valid)
    # Stage 1 computes only its 3 time tokens, not the reference's 8.
    assert inter["ego_condition_kv"].shape == (30, tokens, 256)
    assert inter["scene_decoding"].shape == (10, 30, tokens, 256)
    per_token = lambda k: d[k][0].reshape(30, 8, 256)[:, :tokens]  # noqa: E731
    close(inter["branch_embedding"][valid], d[f"inter/stage{stage}/branch_embedding"][0][valid],
          "branch embedding")
    close(inter["ego_condition_kv"][valid], per_token(f"inter/stage{stage}/ego_condition_kv")[valid],
          "ego time tokens")
    close(inter["scene_decoding"][0][valid],
          per_token(f"inter/stage{stage}/env_decoding_neighbor0")[valid], "scene block")
    close(inter["ego_condition_decoding"][0][valid],
          per_token(f"inter/stage{stage}/ego_condition_decoding_neighbor0")[valid], "ego block")


@pytest.mark.parametrize("stage", [1, 2])
def test_reference_masks_match_our_rules(main_run, golden_model, stage):
    """The reference's additive masks (0 = attend) equal our explicit-validity rules."""
    d, (_, encoding, _, _, outs) = golden_model, main_run
    valid = np.asarray(outs[stage].branch_valid)
    tokens = 3 if stage == 1 else 8
    query_valid = (valid[:, None] & (np.arange(8) < tokens)[None]).reshape(240)
    scene_mask = d[f"inter/stage{stage}/env_attn_mask"][0] == 0
    np.testing.assert_array_equal(scene_mask, query_valid[:, None] & np.asarray(
        encoding.token_valid)[None])
    branch = np.repeat(np.arange(30), 8)
    time = np.tile(np.arange(8), 30)
    causal = (branch[:, None] == branch[None]) & (time[None] <= time[:, None])
    np.testing.assert_array_equal(d[f"inter/stage{stage}/ego_condition_attn_mask"][0] == 0,
                                  causal & query_valid[:, None])


def test_masked_golden_parity(run, params, masked_golden):
    """Padded agents 6..19, invalid predicted agents 6..9, 13 padded stage-2 branches."""
    d = masked_golden
    _, encoding, inter, _, outs = run(params, d)
    np.testing.assert_array_equal(~np.asarray(encoding.token_valid), d["output/encoder/mask"][0])
    close(inter["agent_encodings"], d["inter/encoder/neighbor_encodings"][0], "agent LSTM")
    close(encoding.tokens, d["output/encoder/encoding"][0], "encoding (masked)")
    for stage, steps, _ in STAGES:
        out = outs[stage]
        valid = np.asarray(out.branch_valid)
        assert valid.sum() == (10 if stage == 1 else 17)
        ref_scores = d[f"output/stage{stage}/scores"][0]
        np.testing.assert_array_equal(np.isneginf(np.asarray(out.scores)), np.isneginf(ref_scores))
        close(out.predictions[valid], d[f"output/stage{stage}/agent_predictions"][0][valid, :, :steps],
              f"masked stage {stage} predictions")
        close(out.scores[valid], ref_scores[valid], f"masked stage {stage} scores")
        for ours, key in ((out.cost.latent_features, "latent_interaction_features"),
                          (out.cost.collision_feature, "collision_feature"),
                          (out.cost.ego_features, "ego_features")):
            close(ours[valid], d[f"output/stage{stage}/{key}"][0][valid], f"masked {key}")


def test_bfloat16_close_to_float32(main_run, params, cfg, golden_model):
    """bf16 matmuls (f32 accumulation), stage 2: measured max |pred_bf16 - pred_f32| = 0.028 m
    on predictions up to ~27 m, max score diff 0.003."""
    cfg16 = config_lib.replace(cfg, **{"model.compute_dtype": "bfloat16"})
    scene, _, _, trees, outs = main_run
    out16 = jax.jit(lambda p, s, t: model.score_tree(p, cfg16, s, t, 80))(params, scene, trees[2])
    diff = float(jnp.max(jnp.abs(out16.predictions - outs[2].predictions)))
    score_diff = float(jnp.max(jnp.abs(out16.scores - outs[2].scores)))
    assert out16.predictions.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(out16.predictions)))
    assert 0 < diff < 0.2, f"bf16 vs f32 max prediction diff {diff:.3f} m"
    assert score_diff < 0.03, f"bf16 vs f32 max score diff {score_diff:.4f}"
    print(f"bf16 vs f32: max prediction diff {diff:.4f} m, max score diff {score_diff:.5f}")


def test_reference_kernel_set_keeps_golden_parity(main_run, params, cfg, golden_model):
    """The heavy parity tests above run the default set (kernels 'auto'); the reference set
    reproduces the golden stage-2 predictions and scores too, and agrees with it."""
    assert cfg.model.kernels in ("reference", "xla_cpu")  # configs.load resolved 'auto'
    cfg_ref = config_lib.replace(cfg, **{"model.kernels": "reference"})
    scene, _, _, trees, outs = main_run
    out = jax.jit(lambda p, s, t: model.score_tree(p, cfg_ref, s, t, 80))(params, scene, trees[2])
    valid = np.asarray(out.branch_valid)
    d = golden_model
    close(out.predictions[valid], d["output/stage2/agent_predictions"][0][valid],
          "reference kernels: stage 2 predictions")
    close(out.scores[valid], d["output/stage2/scores"][0][valid], "reference kernels: scores")
    np.testing.assert_allclose(np.asarray(out.predictions), np.asarray(outs[2].predictions),
                               **TOL)


def test_import_errors(golden_model, cfg):
    state = golden_state(golden_model)
    missing = {k: v for k, v in state.items() if k != "decoder/time_embed.weight"}
    with pytest.raises(KeyError, match="decoder/time_embed.weight"):
        model.import_reference_state(missing, cfg=cfg)
    wrong = dict(state, **{"encoder/lane_encoder.point_net.0.weight": np.zeros((64, 6))})
    with pytest.raises(ValueError, match=r"lane_encoder.point_net.0.weight.*\(6, 64\).*\(7, 64\)"):
        model.import_reference_state(wrong, cfg=cfg)
    bad = dict(state, **{"decoder/time_embed.weight": np.full((8, 256), np.nan, np.float32)})
    with pytest.raises(ValueError, match="NaN"):
        model.import_reference_state(bad, cfg=cfg)
    extra = dict(state, **{"decoder/unknown.weight": np.zeros(3)})
    with pytest.raises(KeyError, match="unexpected"):
        model.import_reference_state(extra, cfg=cfg)
    with pytest.raises(KeyError, match="axis_attention"):
        model.import_reference_state(state, cfg=configs.load("paper"))


def test_import_from_npz_path(golden_model, cfg):
    params = model.import_reference_state(require(GOLDEN / "reference_model_b1.npz"), cfg=cfg)
    pe = golden_model["param/encoder/lane_encoder.position_encode.pe"][0]
    np.testing.assert_array_equal(np.asarray(params["constants"]["lane_pe"]), pe)
    kernel = params["params"]["decoder"]["scene_block"]["key"]["kernel"]
    packed = golden_model["param/decoder/environment_decoder.cross_attention.in_proj_weight"]
    np.testing.assert_array_equal(np.asarray(kernel), packed[256:512].T)

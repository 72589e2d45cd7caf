"""The two kernel sets agree: every kernel of xla_cpu against reference (values, gradients
and gradients of gradients, under jit and vmap with shared weights), and the whole tiny model
(forward, training gradients with dropout, vmapped over scenes). Forward mode works with the
reference set and is refused by the tuned one."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from model_helpers import random_scene, random_tree

import configs
from dtpp_jax import config as config_lib
from dtpp_jax import model
from dtpp_jax.model.kernels import KERNEL_SETS, Kernels, kernel_set

REFERENCE, TUNED = kernel_set("reference"), kernel_set("xla_cpu")
BATCH = 3
RATE = 0.25


def _normal(rng, *shape):
    return jnp.asarray(rng.normal(size=shape), jnp.float32)


def _words(rng):
    return jnp.asarray(rng.integers(0, 2**32, size=(BATCH, 2), dtype=np.uint64), jnp.uint32)


# kernel name -> rng -> (batched differentiable args, their vmap axes, batched other args,
#                        call(kernels, *differentiable, *other, compute_dtype)).
def _dense(rng):
    return ((_normal(rng, BATCH, 5, 4), _normal(rng, 4, 6)), (0, None), (),
            lambda k, x, w, cdt: k.dense(x, w, cdt))


def _feed_forward(rng):
    return ((_normal(rng, BATCH, 4, 6), _normal(rng, 6, 10) * 0.7, _normal(rng, 10),
             _normal(rng, 10, 6) * 0.7, _normal(rng, 6)), (0, None, None, None, None),
            (_words(rng),),
            lambda k, x, w1, b1, w2, b2, words, cdt: k.feed_forward(x, w1, b1, w2, b2, words,
                                                                   RATE, cdt))


def _layer_norm(rng):
    x = _normal(rng, BATCH, 7, 16) * 3.0 + _normal(rng, BATCH, 7, 1)
    return ((x, 1.0 + 0.5 * _normal(rng, 16), _normal(rng, 16)), (0, None, None), (),
            lambda k, x, s, b, cdt: k.layer_norm(x, s, b))


def _attention_logits(rng):
    return ((_normal(rng, BATCH, 2, 10, 2, 4), _normal(rng, BATCH, 2, 10, 2, 4)), (0, 0), (),
            lambda k, q, kk, cdt: k.attention_logits(q, kk, cdt))


def _attention_mix(rng):
    probs = jax.nn.softmax(_normal(rng, BATCH, 2, 2, 10, 10), axis=-1)
    return ((probs, _normal(rng, BATCH, 2, 10, 2, 4)), (0, 0), (),
            lambda k, p, v, cdt: k.attention_mix(p, v, cdt))


def _dropped_scene_attention(rng):
    heads, agents, branches, steps, keys = 2, 3, 4, 2, 9
    scene_valid = jnp.asarray(rng.random((BATCH, keys)) > 0.3).at[:, 0].set(True)
    branch_valid = jnp.asarray(rng.random((BATCH, branches)) > 0.3).at[:, 0].set(False)

    def call(k, la, lt, v, sv, bv, words, cdt):
        return k.dropped_scene_attention(la, lt, v, sv, bv, words, rate=RATE, mask_value=-1e9,
                                         compute_dtype=cdt)

    return ((_normal(rng, BATCH, heads, agents, keys), _normal(rng, BATCH, heads, branches,
                                                               steps, keys),
             _normal(rng, BATCH, keys, heads, 4)), (0, 0, 0),
            (scene_valid, branch_valid, _words(rng)), call)


def _max_pooled_matmul(rng):
    return ((_normal(rng, BATCH, 2, 5, 4, 4), _normal(rng, 4, 6)), (0, None), (),
            lambda k, x, w, cdt: k.max_pooled_matmul(x, w, cdt))


def _mean_over_steps(rng):
    return ((_normal(rng, BATCH, 2, 7, 5),), (0,), (), lambda k, x, cdt: k.mean_over_steps(x))


CASES = {"dense": _dense, "feed_forward": _feed_forward, "layer_norm": _layer_norm,
         "attention_logits": _attention_logits, "attention_mix": _attention_mix,
         "dropped_scene_attention": _dropped_scene_attention,
         "max_pooled_matmul": _max_pooled_matmul, "mean_over_steps": _mean_over_steps}


def test_every_kernel_of_the_interface_is_tested_and_implemented():
    names = {f for f in Kernels.__dataclass_fields__ if f != "name"}
    assert names == set(CASES)
    for set_name, kernels in KERNEL_SETS.items():
        assert kernels.name == set_name
        assert all(callable(getattr(kernels, n)) for n in names)
    with pytest.raises(ValueError, match="model.kernels.*'fast'.*reference"):
        kernel_set("fast")


def _batched(kernel_name, kernels, cdt):
    """(loss of the differentiable args, vmapped forward) of one kernel for `kernels`."""
    diff, axes, other, call = CASES[kernel_name](np.random.default_rng(len(kernel_name)))
    forward = jax.vmap(lambda *a: call(kernels, *a, cdt), in_axes=axes + (0,) * len(other))
    shape = jax.eval_shape(forward, *diff, *other).shape
    target = np.random.default_rng(1).normal(size=shape).astype(np.float32)

    def loss(*d):
        # tanh makes the cotangent depend on the output, so a wrong backward shows.
        return jnp.sum(jnp.tanh(forward(*d, *other)) * target)

    return diff, other, forward, loss


def _assert_close(got, want, tol, what):
    for i, (g, e) in enumerate(zip(jax.tree_util.tree_leaves(got),
                                   jax.tree_util.tree_leaves(want))):
        assert g.shape == e.shape and g.dtype == e.dtype, (what, i, g.dtype, e.dtype)
        scale = float(jnp.max(jnp.abs(e))) + 1e-6
        assert scale > 1e-5, (what, i)  # a comparison of zeros could not fail
        np.testing.assert_allclose(np.asarray(g) / scale, np.asarray(e) / scale, atol=tol,
                                   err_msg=f"{what} {i}")


@pytest.mark.parametrize("cdt,tol", [(jnp.float32, 2e-5), (jnp.bfloat16, 3e-2)],
                         ids=["float32", "bfloat16"])
@pytest.mark.parametrize("kernel_name", sorted(CASES))
def test_kernel_values_and_gradients_agree_under_jit_and_vmap(kernel_name, cdt, tol):
    diff, other, tuned_forward, tuned_loss = _batched(kernel_name, TUNED, cdt)
    _, _, ref_forward, ref_loss = _batched(kernel_name, REFERENCE, cdt)
    _assert_close(jax.jit(tuned_forward)(*diff, *other), ref_forward(*diff, *other), tol,
                  "value")
    argnums = tuple(range(len(diff)))
    _assert_close(jax.jit(jax.grad(tuned_loss, argnums))(*diff),
                  jax.grad(ref_loss, argnums)(*diff), tol, "gradient")


@pytest.mark.parametrize("kernel_name", sorted(CASES))
def test_kernel_gradients_of_gradients_agree(kernel_name):
    """Reverse over reverse (e.g. a gradient-norm penalty), float32."""
    diff, _, _, tuned_loss = _batched(kernel_name, TUNED, jnp.float32)
    _, _, _, ref_loss = _batched(kernel_name, REFERENCE, jnp.float32)
    argnums = tuple(range(len(diff)))

    def penalty(loss):
        return lambda *d: sum(jnp.sum(jnp.square(g)) for g in jax.grad(loss, argnums)(*d))

    _assert_close(jax.jit(jax.grad(penalty(tuned_loss), argnums))(*diff),
                  jax.grad(penalty(ref_loss), argnums)(*diff), 1e-4, "second order")


# --- the whole model ---------------------------------------------------------------------

BRANCHES = 5


def _tiny(kernels: str, compute_dtype: str):
    return config_lib.replace(configs.load("tiny"), **{"model.kernels": kernels,
                                                      "model.compute_dtype": compute_dtype})


def _scenes():
    cfg = configs.load("tiny")
    scenes = [random_scene(cfg, seed) for seed in (3, 4)]
    rng = np.random.default_rng(5)
    trees = np.stack([random_tree(rng, BRANCHES, 30) for _ in scenes])
    valid = np.ones((2, BRANCHES), bool)
    valid[:, 2] = False
    batch = jax.tree_util.tree_map(lambda *a: np.stack(a), *scenes)
    return batch, trees, valid


def _training_fn(cfg):
    """Jitted (mean loss, (predictions, scores)) and its parameter gradient, for a batch of
    scenes in training mode (dropout on, one key per scene)."""

    def forward(p, scene, tree, valid, key):
        k_enc, k_dec = jax.random.split(key)
        encoding = model.encode(p, scene, cfg=cfg, dropout_key=k_enc)
        predictions = model.decode(p, encoding, scene, tree, valid, cfg=cfg, dropout_key=k_dec)
        cost = model.branch_cost(p, encoding, scene, tree, predictions, valid, cfg=cfg)
        return predictions, jnp.where(valid, cost.scores, 0.0)

    def loss(trainable, constants, scenes, trees, valid, key):
        p = {"params": trainable, "constants": constants}
        keys = jax.random.split(key, trees.shape[0])
        pred, scores = jax.vmap(forward, in_axes=(None, 0, 0, 0, 0))(p, scenes, trees, valid,
                                                                     keys)
        return jnp.mean(jnp.tanh(pred)) + jnp.mean(jnp.tanh(scores)), (pred, scores)

    return jax.jit(jax.value_and_grad(loss, has_aux=True))


@pytest.fixture(scope="module")
def model_inputs():
    params = model.init_params(jax.random.PRNGKey(7), _tiny("reference", "float32"))
    return params, _scenes()


def test_model_forward_and_training_gradients_agree(model_inputs):
    """float32, training mode (dropout, the scene attention with dropped weights), vmapped
    over scenes with shared parameters (bfloat16 agreement is checked per kernel above)."""
    params, (scenes, trees, valid) = model_inputs
    results = {name: _training_fn(_tiny(name, "float32"))(
        params["params"], params["constants"], scenes, trees, valid, jax.random.PRNGKey(11))
        for name in ("reference", "xla_cpu")}
    (_, outputs), grads = results["xla_cpu"]
    (_, want_outputs), want_grads = results["reference"]
    _assert_close(outputs, want_outputs, 2e-5, "forward")
    flat_ref = jax.tree_util.tree_leaves_with_path(want_grads)
    overall = max(float(jnp.max(jnp.abs(g))) for _, g in flat_ref)
    compared = 0
    for (path, want), got in zip(flat_ref, jax.tree_util.tree_leaves(grads)):
        # Leaves with an exactly-zero gradient (a key bias under softmax) hold rounding noise:
        # compare those against the overall scale.
        scale = max(float(jnp.max(jnp.abs(want))), 1e-3 * overall)
        np.testing.assert_allclose(np.asarray(got) / scale, np.asarray(want) / scale,
                                   atol=5e-5, err_msg=jax.tree_util.keystr(path))
        compared += float(jnp.max(jnp.abs(want))) > 1e-3 * overall
    assert compared > 0.5 * len(flat_ref)


def test_forward_mode_works_with_reference_and_is_refused_by_xla_cpu(model_inputs):
    """jax.jvp through the whole model (encode, decode, cost) with the reference set: the
    tangent along a random parameter direction equals central differences."""
    params, (scenes, trees, valid) = model_inputs
    scene = jax.tree_util.tree_map(lambda a: a[0], scenes)
    padded = np.pad(trees[0], ((0, 0), (0, 50), (0, 0)))

    def outputs(kernels):
        cfg = _tiny(kernels, "float32")

        def fn(trainable):
            out = model.score_tree({"params": trainable, "constants": params["constants"]},
                                   cfg, scene, padded, 30)
            return jnp.concatenate([out.predictions.reshape(-1), out.cost.cost])
        return fn

    fn = outputs("reference")
    rng = np.random.default_rng(8)
    direction = jax.tree_util.tree_map(lambda a: jnp.asarray(rng.normal(size=a.shape) * 1e-4,
                                                             a.dtype), params["params"])

    @jax.jit
    def tangent_and_differences(trainable, d):
        shifted = lambda s: fn(jax.tree_util.tree_map(lambda a, b: a + s * b,  # noqa: E731
                                                      trainable, d))
        return jax.jvp(fn, (trainable,), (d,))[1], (shifted(1.0) - shifted(-1.0)) / 2.0

    tangent, differences = tangent_and_differences(params["params"], direction)
    assert float(jnp.max(jnp.abs(tangent))) > 1e-5  # the direction moves the outputs
    np.testing.assert_allclose(np.asarray(tangent), np.asarray(differences), rtol=0,
                               atol=2e-2 * float(jnp.max(jnp.abs(tangent))))
    with pytest.raises(TypeError, match="custom_vjp"):
        jax.jvp(outputs("xla_cpu"), (params["params"],), (direction,))

"""dropped_scene_attention: the reference equals the plain composition (probs -> dropout ->
mix); the xla_cpu kernel's dropout is live, its gradient matches central differences in
float64, peaked logits and bad arguments are handled. (Its agreement with the reference,
values and gradients under vmap, f32 and bf16: test_kernel_sets.)"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtpp_jax.model.decoder import (scene_attention_logits, scene_attention_mix,
                                    scene_attention_probs)
from dtpp_jax.model.dropout import dropout
from dtpp_jax.model.kernels import reference
from dtpp_jax.model.kernels.xla_cpu import dropped_scene_attention

RATE = 0.3


def _inputs(seed=0, batch=3, agents=4, branches=5, steps=3, keys=11, heads=2, dh=4):
    rng = np.random.default_rng(seed)
    f = lambda *s: jnp.asarray(rng.normal(size=s), jnp.float32)  # noqa: E731
    scene_valid = jnp.asarray(rng.random((batch, keys)) > 0.3).at[:, 0].set(True)
    branch_valid = jnp.asarray(rng.random((batch, branches)) > 0.3).at[:, 0].set(False)
    words = jnp.asarray(rng.integers(0, 2**32, size=(batch, 2)), jnp.uint32)
    return (f(batch, agents, heads, dh), f(batch, branches, steps, heads, dh),
            f(batch, keys, heads, dh), f(batch, keys, heads, dh), scene_valid, branch_valid,
            words, f(batch, agents, branches, steps, heads, dh))


def _attend(kernel, cdt):
    def attend(qa, qt, k, v, scene_valid, branch_valid, words):
        la, lt = scene_attention_logits(qa, qt, k, cdt)
        return kernel(la, lt, v, scene_valid, branch_valid, words, rate=RATE, mask_value=-1e9,
                      compute_dtype=cdt)
    return attend


def _plain(cdt):
    return _attend(reference.dropped_scene_attention, cdt)


def _fused(cdt):
    return _attend(dropped_scene_attention, cdt)


def test_reference_equals_probs_dropout_mix():
    """The reference against the decoder's plain softmax weights, dropped by hand."""
    qa, qt, k, v, sv, bv, words, _ = (a[0] for a in _inputs(seed=3))
    probs = scene_attention_probs(qa, qt, k, scene_valid=sv, branch_valid=bv, mask_value=-1e9)
    want = jnp.einsum("hamnk,khd->amnhd", dropout(probs, words, RATE), v)
    got = _plain(jnp.float32)(qa, qt, k, v, sv, bv, words)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-6)


def test_dropout_changes_the_output_and_words_matter():
    """Not a silent no-op: other words give another mask, rate 0 equals the plain softmax."""
    qa, qt, k, v, sv, bv, words, _ = _inputs(seed=1)
    attend = jax.vmap(_fused(jnp.float32))
    a = attend(qa, qt, k, v, sv, bv, words)
    b = attend(qa, qt, k, v, sv, bv, words + 1)
    assert float(jnp.max(jnp.abs(a - b))) > 1e-3

    def no_dropout(qa, qt, k, v, sv, bv, w):
        la, lt = scene_attention_logits(qa, qt, k)
        return dropped_scene_attention(la, lt, v, sv, bv, w, rate=0.0, mask_value=-1e9)

    def softmax_mix(qa, qt, k, v, sv, bv, w):
        return scene_attention_mix(scene_attention_probs(qa, qt, k, scene_valid=sv,
                                                         branch_valid=bv, mask_value=-1e9), v)
    np.testing.assert_allclose(np.asarray(jax.vmap(no_dropout)(qa, qt, k, v, sv, bv, words)),
                               np.asarray(jax.vmap(softmax_mix)(qa, qt, k, v, sv, bv, words)),
                               rtol=1e-5, atol=1e-6)


def test_central_differences_in_float64():
    """The reverse rule against central differences of the function itself (float64)."""
    with jax.enable_x64(True):
        qa, qt, k, v, sv, bv, words, target = _inputs(seed=2, batch=1)
        la, lt = (x.astype(jnp.float64) for x in scene_attention_logits(qa[0], qt[0], k[0]))
        vv, tt = v[0].astype(jnp.float64), target[0].astype(jnp.float64)

        def f(la, lt, vv):
            out = dropped_scene_attention(la, lt, vv, sv[0], bv[0], words[0], rate=RATE,
                                          mask_value=-1e9, compute_dtype=jnp.float64)
            return jnp.sum(jnp.tanh(out) * tt)

        grads = jax.grad(f, argnums=(0, 1, 2))(la, lt, vv)
        rng = np.random.default_rng(5)
        for i, x in enumerate((la, lt, vv)):
            direction = jnp.asarray(rng.normal(size=x.shape))
            args = [la, lt, vv]
            eps = 1e-6
            plus = list(args)
            plus[i] = x + eps * direction
            minus = list(args)
            minus[i] = x - eps * direction
            numeric = (f(*plus) - f(*minus)) / (2 * eps)
            analytic = jnp.sum(grads[i] * direction)
            np.testing.assert_allclose(float(analytic), float(numeric), rtol=1e-6, atol=1e-9)


def test_bad_rate_is_refused():
    qa, qt, k, v, sv, bv, words, _ = _inputs(batch=1)
    la, lt = scene_attention_logits(qa[0], qt[0], k[0])
    with pytest.raises(ValueError, match="rate"):
        dropped_scene_attention(la, lt, v[0], sv[0], bv[0], words[0], rate=1.0, mask_value=-1e9)


def test_peaked_logits_equal_the_masked_softmax():
    """The factorised stabiliser (each part's own max) is exact for peaked rows too: logits
    with a spread of ~+-40 per part, and rows whose two parts peak at different keys."""
    rng = np.random.default_rng(7)
    heads, agents, branches, steps, keys = 2, 3, 4, 2, 9
    la = jnp.asarray(rng.normal(size=(heads, agents, keys)) * 12, jnp.float32)
    lt = jnp.asarray(rng.normal(size=(heads, branches, steps, keys)) * 12, jnp.float32)
    la = la.at[:, :, 0].add(40.0)
    lt = lt.at[:, :, :, 1].add(40.0)
    v = jnp.asarray(rng.normal(size=(keys, heads, 4)), jnp.float32)
    sv = jnp.ones((keys,), bool).at[3].set(False)
    bv = jnp.ones((branches,), bool).at[2].set(False)
    words = jnp.asarray([5, 6], jnp.uint32)
    got = dropped_scene_attention(la, lt, v, sv, bv, words, rate=RATE, mask_value=-1e9)
    probs = jax.nn.softmax(jnp.where(bv[None, None, :, None, None] & sv[None, None, None, None],
                                     la[:, :, None, None] + lt[:, None], -1e9), axis=-1)
    want = scene_attention_mix(dropout(probs, words, RATE), v)
    assert bool(jnp.all(jnp.isfinite(got)))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)


def test_a_soft_mask_value_is_refused():
    """Masked keys get weight exactly 0, which a mask value like -5 would not give."""
    qa, qt, k, v, sv, bv, words, _ = _inputs(batch=1)
    la, lt = scene_attention_logits(qa[0], qt[0], k[0])
    with pytest.raises(ValueError, match="mask_value"):
        dropped_scene_attention(la, lt, v[0], sv[0], bv[0], words[0], rate=0.1, mask_value=-5.0)

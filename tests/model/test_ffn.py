"""kernels.xla_cpu feed_forward: its forward equals the reference FFN (Linear, GELU, hashed
dropout, Linear) and its hand-written backward equals autodiff of the reference, with
dropout, under vmap with per-sample dropout words and shared weights, in float32 and
bfloat16; the reference itself equals the FFN written out from jnp primitives."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtpp_jax.model.dropout import keep_mask
from dtpp_jax.model.kernels import reference
from dtpp_jax.model.kernels.common import gelu, gelu_derivative
from dtpp_jax.model.kernels.xla_cpu import feed_forward

RATE = 0.25


def _params(seed=0, d=6, f=10):
    rng = np.random.default_rng(seed)
    return tuple(jnp.asarray(rng.normal(size=s) * 0.7, jnp.float32)
                 for s in ((d, f), (f,), (f, d), (d,)))


_plain = reference.feed_forward


def test_reference_equals_the_ffn_written_out():
    """The reference against an independent float32 computation: matmuls, erf GELU, the
    keep mask applied by hand."""
    x, _, words = _batch()
    w1, b1, w2, b2 = _params()
    z = jnp.einsum("...d,df->...f", x[0], w1) + b1[None, None]
    hidden = jax.nn.gelu(z, approximate=False)
    hidden = jnp.where(keep_mask(hidden.shape, words[0], RATE), hidden / (1 - RATE), 0.0)
    want = jnp.einsum("...f,fd->...d", hidden, w2) + b2[None, None]
    got = _plain(x[0], w1, b1, w2, b2, words[0], RATE, jnp.float32)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)


def _batch(seed=1, batch=3, rows=(4, 5), d=6):
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.normal(size=(batch,) + rows + (d,)), jnp.float32)
    target = jnp.asarray(rng.normal(size=x.shape), jnp.float32)
    words = jnp.asarray(rng.integers(0, 2**32, size=(batch, 2), dtype=np.uint64), jnp.uint32)
    return x, target, words


def _loss(ffn, rate, dtype):
    def loss(x, w1, b1, w2, b2, words, target):
        def one(xi, wi, ti):
            # tanh makes the cotangent depend on the output, so a wrong backward shows.
            return jnp.sum(jnp.tanh(ffn(xi, w1, b1, w2, b2, wi, rate, dtype)) * ti)
        return jnp.sum(jax.vmap(one)(x, words, target))
    return loss


@pytest.mark.parametrize("rate", [0.0, RATE])
def test_forward_equals_plain_layers(rate):
    x, _, words = _batch()
    params = _params()
    got = jax.vmap(lambda xi, wi: feed_forward(xi, *params, wi, rate, jnp.float32))(x, words)
    want = jax.vmap(lambda xi, wi: _plain(xi, *params, wi, rate, jnp.float32))(x, words)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-6)
    if rate:  # the mask differs between samples (per-sample words) and drops something
        hidden = jax.vmap(lambda xi, wi: _plain(xi, *params, wi, rate, jnp.float32))
        assert not np.allclose(np.asarray(hidden(x, words)),
                               np.asarray(hidden(x, jnp.roll(words, 1, axis=0))))


@pytest.mark.parametrize("rate", [0.0])  # rate > 0: test_kernel_sets
@pytest.mark.parametrize("dtype,tol", [(jnp.float32, 2e-5), (jnp.bfloat16, 2e-2)])
def test_gradients_equal_autodiff_of_plain_layers(rate, dtype, tol):
    x, target, words = _batch()
    params = _params()
    args = (x, *params, words, target)
    argnums = (0, 1, 2, 3, 4)
    got = jax.grad(_loss(feed_forward, rate, dtype), argnums)(*args)
    want = jax.grad(_loss(_plain, rate, dtype), argnums)(*args)
    for name, g, e in zip(("x", "w1", "b1", "w2", "b2"), got, want):
        assert g.shape == e.shape and g.dtype == e.dtype, name
        scale = float(np.max(np.abs(np.asarray(e)))) + 1e-6
        np.testing.assert_allclose(np.asarray(g) / scale, np.asarray(e) / scale,
                                   atol=tol, err_msg=name)


def test_gradient_matches_central_differences():
    """Directional derivative along a random direction of every float input, all in float64
    (operands, accumulation and gradients)."""
    with jax.enable_x64(True):
        x, target, words = _batch(batch=2, rows=(3,))
        floats = tuple(jnp.asarray(a, jnp.float64) for a in (x,) + _params())
        target = jnp.asarray(target, jnp.float64)
        loss = _loss(feed_forward, RATE, jnp.float64)
        rng = np.random.default_rng(7)
        dirs = tuple(jnp.asarray(rng.normal(size=a.shape)) for a in floats)
        grads = jax.grad(loss, (0, 1, 2, 3, 4))(*floats, words, target)
        assert all(g.dtype == jnp.float64 for g in grads), [g.dtype for g in grads]
        analytic = sum(float(jnp.sum(g * d)) for g, d in zip(grads, dirs))
        eps = 1e-5
        shifted = lambda s: float(loss(*(a + s * d for a, d in zip(floats, dirs)),  # noqa: E731
                                       words, target))
        numeric = (shifted(eps) - shifted(-eps)) / (2 * eps)
    assert abs(analytic - numeric) <= 1e-8 * max(1.0, abs(numeric))


def test_rate_outside_unit_interval_is_refused():
    x, _, words = _batch()
    with pytest.raises(ValueError, match="rate"):
        feed_forward(x[0], *_params(), words[0], -0.1, jnp.float32)


def test_gelu_derivative_equals_autodiff():
    z = jnp.linspace(-6.0, 6.0, 1001, dtype=jnp.float32)
    want = jax.vmap(jax.grad(gelu))(z)
    np.testing.assert_allclose(np.asarray(gelu_derivative(z)), np.asarray(want), atol=2e-6)

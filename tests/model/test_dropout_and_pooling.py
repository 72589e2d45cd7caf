"""The hashed dropout mask (rate, independence, determinism, scaling), the custom
gradient of the cost network's max-pooled matmul (against autodiff of the plain form) and
its chained mean over time steps (against the reference kernels)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import linen as nn

from dtpp_jax.model.dropout import Dropout, dropout, keep_mask
from dtpp_jax.model.kernels import reference
from dtpp_jax.model.kernels.xla_cpu import max_pooled_matmul, mean_over_steps

WORDS = jnp.asarray([12345, 678910], jnp.uint32)


@pytest.mark.parametrize("rate", [0.1, 0.5])
def test_keep_rate_matches(rate):
    keep = np.asarray(keep_mask((400, 500), WORDS, rate))
    # 200k Bernoulli draws: the standard error of the mean is < 1.2e-3.
    assert abs(keep.mean() - (1 - rate)) < 5e-3


def test_masks_are_independent_across_keys_positions_and_shapes():
    a = np.asarray(keep_mask((200_000,), WORDS, 0.5))
    b = np.asarray(keep_mask((200_000,), jnp.asarray([12346, 678910], jnp.uint32), 0.5))
    c = np.asarray(keep_mask((200_000,), jnp.asarray([12345, 678911], jnp.uint32), 0.5))
    for other in (b, c, np.roll(a, 1)):
        # agreement of two independent fair masks is 0.5 +- 0.0011
        assert abs(np.mean(a == other) - 0.5) < 0.006
    # neighbouring elements are not correlated (lag-1 and lag-64 autocorrelation)
    centred = a - a.mean()
    for lag in (1, 64):
        assert abs(np.mean(centred[:-lag] * centred[lag:])) / centred.var() < 0.01


def test_dropout_scales_kept_entries_and_zeros_the_rest():
    x = jnp.full((1000,), 2.0, jnp.float32)
    y = np.asarray(dropout(x, WORDS, 0.2))
    assert set(np.unique(y)) <= {0.0, np.float32(2.0 / 0.8)}
    assert np.array_equal(y != 0, np.asarray(keep_mask((1000,), WORDS, 0.2)))


def test_module_is_deterministic_in_its_key_and_identity_when_deterministic():
    x = jnp.ones((64, 32), jnp.float32)
    module = Dropout(0.3)
    run = lambda k, det: module.apply({}, x, det, rngs={"dropout": k})  # noqa: E731
    k1, k2 = jax.random.PRNGKey(0), jax.random.PRNGKey(1)
    assert np.array_equal(run(k1, False), run(k1, False))
    assert not np.array_equal(run(k1, False), run(k2, False))
    assert np.array_equal(run(k1, True), x)


def test_sites_in_one_module_get_different_masks():
    class Two(nn.Module):
        @nn.compact
        def __call__(self, x):
            return Dropout(0.5)(x, False), Dropout(0.5)(x, False)

    a, b = Two().apply({}, jnp.ones((10_000,)), rngs={"dropout": jax.random.PRNGKey(3)})
    assert abs(np.mean((np.asarray(a) == 0) == (np.asarray(b) == 0)) - 0.5) < 0.03


def test_bad_rate_is_rejected():
    with pytest.raises(ValueError, match="rate"):
        keep_mask((3,), WORDS, 1.0)


def test_max_pooled_matmul_gradient_matches_autodiff():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(3, 5, 7, 4)), jnp.float32)
    x = x.at[:, 3:].set(0.0)  # two invalid (zero) agents: tied rows
    kernel = jnp.asarray(rng.normal(size=(4, 6)), jnp.float32)
    cotangent = jnp.asarray(rng.normal(size=(3, 7, 6)), jnp.float32)
    ours = lambda x, w: jnp.sum(max_pooled_matmul(x, w) * cotangent)  # noqa: E731
    plain = lambda x, w: jnp.sum(reference.max_pooled_matmul(x, w) * cotangent)  # noqa: E731
    assert float(ours(x, kernel)) == pytest.approx(float(plain(x, kernel)), rel=1e-6)
    gx, gw = jax.grad(ours, (0, 1))(x, kernel)
    px, pw = jax.grad(plain, (0, 1))(x, kernel)
    np.testing.assert_allclose(gw, pw, rtol=1e-5, atol=1e-5)
    # valid rows agree; tied zero rows may share the cotangent differently (same kernel grad)
    np.testing.assert_allclose(gx[:, :3], px[:, :3], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(jnp.sum(gx[:, 3:], 1), jnp.sum(px[:, 3:], 1), rtol=1e-5,
                               atol=1e-5)


def test_max_pooled_matmul_gradient_matches_central_differences():
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(2, 4, 3, 5)), jnp.float64 if jax.config.x64_enabled
                    else jnp.float32)
    kernel = jnp.asarray(rng.normal(size=(5, 3)), x.dtype)
    loss = lambda w: jnp.sum(jnp.sin(max_pooled_matmul(x, w)))  # noqa: E731
    grad = np.asarray(jax.grad(loss)(kernel))
    eps = 1e-2
    for i, j in [(0, 0), (2, 1), (4, 2)]:
        step = jnp.zeros_like(kernel).at[i, j].set(eps)
        numeric = (float(loss(kernel + step)) - float(loss(kernel - step))) / (2 * eps)
        assert grad[i, j] == pytest.approx(numeric, rel=2e-2, abs=2e-3)


def test_mean_over_steps_matches_the_plain_mean_and_its_gradient():
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(3, 4, 80, 6)), jnp.float32)  # vmapped (B, M, T, I)
    chained = jax.jit(jax.vmap(mean_over_steps))
    np.testing.assert_allclose(chained(x), jax.vmap(reference.mean_over_steps)(x), rtol=1e-6,
                               atol=1e-6)
    weights = jnp.asarray(rng.normal(size=(3, 4, 6)), jnp.float32)
    ours = lambda x: jnp.sum(jnp.sin(jax.vmap(mean_over_steps)(x)) * weights)  # noqa: E731
    plain_mean = jax.vmap(reference.mean_over_steps)
    plain = lambda x: jnp.sum(jnp.sin(plain_mean(x)) * weights)  # noqa: E731
    np.testing.assert_allclose(jax.grad(ours)(x), jax.grad(plain)(x), rtol=1e-5, atol=1e-7)
    # one time step is its own mean; a step's change moves the mean by 1/T of it
    np.testing.assert_array_equal(mean_over_steps(x[0, :, :1]), x[0, :, 0])
    bumped = mean_over_steps(x[0].at[:, 7].add(8.0)) - mean_over_steps(x[0])
    np.testing.assert_allclose(bumped, np.full((4, 6), 0.1), rtol=1e-4)


def test_masks_differ_per_sample_under_jit_and_vmap_and_keep_dtype():
    keys = jax.random.split(jax.random.PRNGKey(5), 4)
    x = jnp.ones((4, 5000), jnp.bfloat16)

    @jax.jit
    def run(keys, x):
        return jax.vmap(lambda k, v: Dropout(0.1).apply({}, v, False, rngs={"dropout": k}))(
            keys, x)

    y = run(keys, x)
    assert y.dtype == jnp.bfloat16
    dropped = np.asarray(y == 0)
    assert all(abs(dropped[i].mean() - 0.1) < 0.02 for i in range(4))
    for i in range(1, 4):  # independent masks: agreement of dropped sets ~ 0.1^2 + 0.9^2
        assert abs(np.mean(dropped[0] == dropped[i]) - 0.82) < 0.03
    kept = np.asarray(y[~dropped].astype(jnp.float32))
    np.testing.assert_allclose(kept, np.float32(jnp.bfloat16(1 / 0.9)), rtol=0)


def test_signed_words_and_integer_inputs():
    signed = keep_mask((100_000,), jnp.asarray([-3, 7], jnp.int32), 0.3)
    assert abs(float(np.mean(signed)) - 0.7) < 0.01
    with pytest.raises(TypeError, match="floating"):
        dropout(jnp.ones((3,), jnp.int32), WORDS, 0.1)


def test_max_pooled_matmul_bf16_gradient_close_to_autodiff():
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(3, 5, 7, 8)), jnp.float32)
    kernel = jnp.asarray(rng.normal(size=(8, 6)), jnp.float32)
    cotangent = jnp.asarray(rng.normal(size=(3, 7, 6)), jnp.float32)
    ours = lambda w: jnp.sum(max_pooled_matmul(x, w, jnp.bfloat16) * cotangent)  # noqa: E731
    plain = lambda w: jnp.sum(reference.max_pooled_matmul(x, w) * cotangent)  # noqa: E731
    np.testing.assert_allclose(jax.jit(jax.grad(ours))(kernel), jax.grad(plain)(kernel),
                               rtol=2e-2, atol=5e-2)

"""layer_norm of both kernel sets: PyTorch's LayerNorm forward (against the textbook formula),
and the xla_cpu reverse rule (row sums as matvecs) equal to autodiff of the reference, under
jit and vmap, in the inputs' dtypes."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtpp_jax.model.kernels import reference
from dtpp_jax.model.kernels.reference import LAYER_NORM_EPS
from dtpp_jax.model.kernels.xla_cpu import layer_norm


def plain_layer_norm(x, scale, bias, eps=LAYER_NORM_EPS):
    """The textbook formula, differentiated by autodiff (the reference for the rule)."""
    x = x.astype(jnp.float32)
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    last = (1,) * (x.ndim - 1) + (-1,)
    return (x - mean) / jnp.sqrt(var + eps) * jnp.reshape(scale, last) + jnp.reshape(bias, last)


def _inputs(seed, shape=(3, 7, 64)):
    keys = jax.random.split(jax.random.PRNGKey(seed), 4)
    # Rows with their own offsets and spreads, so that the centring matters.
    x = (jax.random.normal(keys[0], shape) * jax.random.uniform(keys[1], shape[:-1] + (1,),
                                                                minval=0.1, maxval=5.0)
         + 3.0 * jax.random.normal(keys[2], shape[:-1] + (1,)))
    scale = 1.0 + 0.5 * jax.random.normal(keys[3], shape[-1:])
    bias = jnp.linspace(-1.0, 1.0, shape[-1])
    target = jax.random.normal(jax.random.PRNGKey(seed + 100), shape)
    return x, scale, bias, target


def _loss(norm, target):
    return lambda x, s, b: jnp.sum(jnp.tanh(norm(x, s, b)) * target)


@pytest.mark.parametrize("norm", [reference.layer_norm, layer_norm], ids=["reference", "xla_cpu"])
def test_forward_equals_the_plain_formula_and_pytorch_numbers(norm):
    x, scale, bias, _ = _inputs(0)
    np.testing.assert_allclose(norm(x, scale, bias), plain_layer_norm(x, scale, bias),
                               rtol=1e-5, atol=1e-5)
    # A hand-computed row: [1, 2, 3, 4] -> mean 2.5, var 1.25.
    row = norm(jnp.array([[1.0, 2.0, 3.0, 4.0]]), jnp.ones(4), jnp.zeros(4))
    expected = (np.array([1, 2, 3, 4]) - 2.5) / np.sqrt(1.25 + 1e-5)
    np.testing.assert_allclose(np.asarray(row)[0], expected, rtol=1e-6)


@pytest.mark.parametrize("batched", [False, True])
def test_gradients_equal_autodiff_of_the_plain_formula(batched):
    x, scale, bias, target = _inputs(1)
    got_fn = jax.grad(_loss(layer_norm, target), argnums=(0, 1, 2))
    ref_fn = jax.grad(_loss(reference.layer_norm, target), argnums=(0, 1, 2))
    if batched:  # vmapped over the leading axis, parameters shared (as the model does)
        def over_batch(fn):
            return lambda x, s, b: jax.vmap(lambda xi, ti: _loss(fn, ti)(xi, s, b))(x, target).sum()
        got_fn = jax.grad(over_batch(layer_norm), argnums=(0, 1, 2))
        ref_fn = jax.grad(over_batch(reference.layer_norm), argnums=(0, 1, 2))
    got = jax.jit(got_fn)(x, scale, bias)
    ref = ref_fn(x, scale, bias)
    for name, g, e in zip(("x", "scale", "bias"), got, ref):
        size = float(jnp.max(jnp.abs(e)))
        assert size > 0, name
        np.testing.assert_allclose(np.asarray(g) / size, np.asarray(e) / size, atol=2e-6,
                                   err_msg=name)


def test_gradients_come_back_in_the_input_dtypes():
    x, scale, bias, target = _inputs(2)
    xb = x.astype(jnp.bfloat16)
    gx, gs, gb = jax.grad(_loss(layer_norm, target), argnums=(0, 1, 2))(xb, scale, bias)
    assert gx.dtype == jnp.bfloat16 and gs.dtype == gb.dtype == jnp.float32
    ref = jax.grad(_loss(reference.layer_norm, target))(xb.astype(jnp.float32), scale, bias)
    np.testing.assert_allclose(np.asarray(gx, np.float32), ref, rtol=2e-2,
                               atol=2e-2 * float(jnp.max(jnp.abs(ref))))

"""kernels.xla_cpu.matmul: dense's hand-written backward equals autodiff of the reference dense
under every batching a model meets (shared weight, per-element weight, nested vmap,
lax.scan), and the weight gradient of a shared weight is one folded contraction, not one dot
per sample; the bf16 operands of the weight gradients and of the attention matmuls stay bf16
when compiled."""
from __future__ import annotations

import re

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest

from dtpp_jax.model.kernels import reference
from dtpp_jax.model.kernels.xla_cpu.matmul import (attention_logits, attention_mix,
                                                   batched_matmul, dense, kept_transpose,
                                                   weight_gradient)


def _data(seed=0, batch=(3,), rows=5, k=4, n=6):
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.normal(size=batch + (rows, k)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(k, n)), jnp.float32)
    target = jnp.asarray(rng.normal(size=batch + (rows, n)), jnp.float32)
    return x, w, target


def _loss(mm, x, w, target):
    # tanh makes the cotangent depend on the output, so a wrong backward shows.
    return jnp.sum(jnp.tanh(mm(x, w)) * target)


def _assert_grads_match(fn_dense, fn_plain, *args):
    got = jax.grad(fn_dense, argnums=(0, 1))(*args)
    want = jax.grad(fn_plain, argnums=(0, 1))(*args)
    for g, e in zip(got, want):
        assert g.shape == e.shape and g.dtype == e.dtype
        np.testing.assert_allclose(np.asarray(g), np.asarray(e), rtol=1e-5, atol=1e-5)


def test_forward_equals_matmul():
    x, w, _ = _data()
    np.testing.assert_allclose(np.asarray(dense(x, w)), np.asarray(x @ w), rtol=1e-6, atol=1e-6)


def test_shared_weight_under_vmap():
    x, w, target = _data()

    def batched(mm):
        return lambda x, w: jnp.sum(jax.vmap(lambda xi, ti: _loss(mm, xi, w, ti))(x, target))

    _assert_grads_match(batched(dense), batched(reference.dense), x, w)


def test_per_element_weight_under_vmap():
    """vmap over the weights too (an ensemble): each element keeps its own gradient."""
    x, w, target = _data()
    ws = jnp.stack([w, 2.0 * w, -w])

    def batched(mm):
        return lambda x, ws: jnp.sum(jax.vmap(lambda xi, wi, ti: _loss(mm, xi, wi, ti))(
            x, ws, target))

    _assert_grads_match(batched(dense), batched(reference.dense), x, ws)


def test_nested_vmap_and_leading_axes():
    x, w, target = _data(batch=(2, 3))

    def batched(mm):
        inner = jax.vmap(lambda xi, ti, w: _loss(mm, xi, w, ti), in_axes=(0, 0, None))
        outer = jax.vmap(inner, in_axes=(0, 0, None))
        return lambda x, w: jnp.sum(outer(x, target, w))

    _assert_grads_match(batched(dense), batched(reference.dense), x, w)
    # Unbatched, with several leading axes folded into rows.
    _assert_grads_match(lambda x, w: _loss(dense, x, w, target),
                        lambda x, w: _loss(reference.dense, x, w, target), x, w)


def test_inside_scan_under_vmap():
    """The LSTM's use: the same weight applied at every step of a scan, vmapped."""
    x, w, _ = _data(k=4, n=4)

    def batched(mm):
        def one(xi, w):
            def body(h, row):
                h = jnp.tanh(mm(h[None], w)[0] + row)
                return h, None
            return jnp.sum(jax.lax.scan(body, jnp.zeros((4,)), xi)[0])
        return lambda x, w: jnp.sum(jax.vmap(one, in_axes=(0, None))(x, w))

    _assert_grads_match(batched(dense), batched(reference.dense), x, w)


def test_bfloat16_gradient_close_to_float32():
    x, w, target = _data(rows=64, k=32, n=48)

    def loss(cdt):
        return lambda x, w: jnp.sum(jax.vmap(lambda xi, ti: _loss(
            lambda a, b: dense(a, b, cdt), xi, w, ti))(x, target))

    got = jax.grad(loss(jnp.bfloat16), argnums=(0, 1))(x, w)
    want = jax.grad(loss(jnp.float32), argnums=(0, 1))(x, w)
    for g, e in zip(got, want):
        assert g.dtype == jnp.float32
        scale = float(jnp.max(jnp.abs(e)))
        assert float(jnp.max(jnp.abs(g - e))) < 0.03 * scale


def _dot_output_shapes(jaxpr):
    shapes = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            shapes.append(tuple(eqn.outvars[0].aval.shape))
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            shapes.extend(_dot_output_shapes(sub))
    return shapes


@pytest.mark.parametrize("cdt", [jnp.float32, jnp.bfloat16])
def test_shared_weight_gradient_is_one_folded_dot(cdt):
    """No per-sample (B, K, N) weight gradient is built for a weight shared over vmap."""
    x, w, target = _data(batch=(7,))
    loss = lambda x, w: jnp.sum(jax.vmap(lambda xi, ti: _loss(  # noqa: E731
        lambda a, b: dense(a, b, cdt), xi, w, ti))(x, target))
    shapes = _dot_output_shapes(jax.make_jaxpr(jax.grad(loss, argnums=1))(x, w).jaxpr)
    assert (4, 6) in shapes, shapes
    assert not any(len(s) == 3 and s[0] == 7 and s[1:] == (4, 6) for s in shapes), shapes


def test_weight_gradient_sums_leading_axes():
    x, w, _ = _data(batch=(2, 3))
    g = jnp.ones(x.shape[:-1] + (6,))
    np.testing.assert_allclose(np.asarray(weight_gradient(x, g, w)),
                               np.asarray(jnp.einsum("abrk,abrn->kn", x, g)), rtol=1e-5)


def test_forward_mode_is_refused():
    """A custom VJP: jvp through it raises instead of returning a wrong tangent."""
    x, w, _ = _data()
    with pytest.raises(TypeError):
        jax.jvp(lambda w: dense(x, w), (w,), (jnp.ones_like(w),))


def test_gradient_of_a_gradient():
    """Reverse over reverse (e.g. a penalty on the gradient norm) equals autodiff's."""
    x, w, target = _data()

    def grad_norm(mm):
        inner = lambda w: jnp.sum(jax.vmap(lambda xi, ti: _loss(mm, xi, w, ti))(x, target))  # noqa: E731
        return lambda w: jnp.sum(jnp.square(jax.grad(inner)(w)))

    got, want = jax.grad(grad_norm(dense))(w), jax.grad(grad_norm(reference.dense))(w)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4, atol=1e-5)


def _bf16(a):
    return jnp.asarray(a, jnp.bfloat16)


@pytest.mark.parametrize("batch,rows,k,n", [(3, 16, 8, 24), (3, 16, 24, 8), (3, 16, 16, 16),
                                            (3, 15, 24, 8), (1, 17 * 19, 8, 24),
                                            (1, 17 * 19, 24, 8)])
def test_bfloat16_weight_gradient_equals_float32_contraction(batch, rows, k, n):
    """Both layouts of the bfloat16 path (narrower operand transposed: x when K <= N, g when
    K > N), under vmap (the batch folds into the rows: 48 and 45 rows) and unbatched with a
    row count without a factor below 16 (323: the plain-transpose fallback): the contraction
    of the same bfloat16 values accumulated in float32."""
    rng = np.random.default_rng(rows + k + n)
    x = _bf16(rng.normal(size=(batch, rows, k)))
    g = _bf16(rng.normal(size=(batch, rows, n)))
    w = jnp.zeros((k, n), jnp.float32)
    if batch == 1:
        got = jax.jit(weight_gradient)(x[0], g[0], w)
    else:
        got = jax.jit(jax.vmap(weight_gradient, in_axes=(0, 0, None), out_axes=None))(x, g, w)
    want = jnp.einsum("brk,brn->kn", x.astype(jnp.float32), g.astype(jnp.float32))
    assert got.shape == (k, n) and got.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-4)


def test_float64_gradients_stay_float64():
    """With jax_enable_x64, float64 operands accumulate and return in float64."""
    with jax.enable_x64(True):
        x, w, target = (jnp.asarray(a, jnp.float64) for a in _data())
        loss = lambda x, w: jnp.sum(jax.vmap(lambda xi, ti: _loss(  # noqa: E731
            lambda a, b: dense(a, b, jnp.float64), xi, w, ti))(x, target))
        gx, gw = jax.grad(loss, argnums=(0, 1))(x, w)
        assert gx.dtype == gw.dtype == jnp.float64


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA:CPU's rewrite of the dot")
@pytest.mark.parametrize("k,n", [(16, 64), (64, 16)])
def test_bfloat16_weight_gradient_operands_stay_bfloat16(k, n):
    """The reason for _transposed_copy: the compiled gradient converts neither (rows, K) nor
    (rows, N) operand to float32 (XLA's fold of a plain transpose into the dot does)."""
    rows = 256
    x, g = _bf16(np.ones((rows, k))), _bf16(np.ones((rows, n)))
    text = jax.jit(weight_gradient).lower(x, g, jnp.zeros((k, n))).compile().as_text()
    upcasts = re.findall(r"= f32\[(\d+),(\d+)\]\S* (?:convert|fusion)\(", text)
    assert not [s for s in upcasts if int(s[0]) * int(s[1]) >= rows * min(k, n)], upcasts


def _heads_data(seed=3, batch=2, heads=3, q=10, n=6, d=4):
    rng = np.random.default_rng(seed)
    a = jnp.asarray(rng.normal(size=(batch, heads, q, n)), jnp.float32)
    b = jnp.asarray(rng.normal(size=(batch, heads, n, d)), jnp.float32)
    target = jnp.asarray(rng.normal(size=(batch, heads, q, d)), jnp.float32)
    return a, b, target


@pytest.mark.parametrize("cdt,tol", [(jnp.float32, 1e-5), (jnp.bfloat16, 3e-2)])
def test_batched_matmul_gradients_equal_autodiff_under_vmap(cdt, tol):
    """The per-head mix of the decoder's scene attention: forward and both gradients equal
    autodiff of the plain matmul (on the same compute-dtype operands), vmapped over scenes."""
    a, b, target = _heads_data()

    def loss(mm):
        return lambda a, b: jnp.sum(jax.vmap(lambda ai, bi, ti: jnp.sum(
            jnp.tanh(mm(ai, bi)) * ti))(a, b, target))

    plain = lambda x, y: jnp.matmul(x.astype(cdt), y.astype(cdt),  # noqa: E731
                                    preferred_element_type=jnp.float32)
    mine = lambda x, y: batched_matmul(x, y, cdt)  # noqa: E731
    np.testing.assert_allclose(np.asarray(jax.vmap(mine)(a, b)),
                               np.asarray(jax.vmap(plain)(a, b)), rtol=1e-6, atol=1e-6)
    got = jax.jit(jax.grad(loss(mine), argnums=(0, 1)))(a, b)
    want = jax.grad(loss(plain), argnums=(0, 1))(a, b)
    for g, e in zip(got, want):
        assert g.shape == e.shape and g.dtype == jnp.float32
        scale = float(jnp.max(jnp.abs(e)))
        np.testing.assert_allclose(np.asarray(g) / scale, np.asarray(e) / scale, atol=tol)


@pytest.mark.parametrize("shape,perm", [((6, 4, 5), (1, 0, 2)), ((2, 3, 4, 5), (0, 2, 3, 1)),
                                        ((1, 7, 9, 4), (0, 2, 1, 3)), ((7, 13), (1, 0))])
def test_kept_transpose_equals_transpose(shape, perm):
    """Any axis order, the split axis moved or not; (7, 13) has no factor below 16 (the
    plain-transpose fallback)."""
    a = jnp.asarray(np.random.default_rng(0).normal(size=shape), jnp.float32)
    got = kept_transpose(a, perm)
    np.testing.assert_array_equal(np.asarray(got), np.transpose(np.asarray(a), perm))
    g = jax.grad(lambda x: jnp.sum(jnp.sin(kept_transpose(x, perm)) * got))(a)
    want = jax.grad(lambda x: jnp.sum(jnp.sin(jnp.transpose(x, perm)) * got))(a)
    np.testing.assert_allclose(np.asarray(g), np.asarray(want), rtol=1e-6)


def _dot_operand_dtypes(text):
    """(lhs, rhs) dtypes of every dot in compiled HLO text."""
    dtypes = dict(re.findall(r"%([\w.\-]+) = (\w+)\[", text))
    dtypes.update(re.findall(r"([\w.\-]+): (\w+)\[", text))
    return [(dtypes.get(a), dtypes.get(b))
            for a, b in re.findall(r" dot\(%([\w.\-]+), %([\w.\-]+)\)", text)]


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA:CPU's rewrite of the dot")
def test_bfloat16_attention_dots_stay_bfloat16():
    """The reason for kept_transpose: the encoder's bf16 attention, vmapped over scenes,
    forward and backward, compiles to bf16 dots (with plain transposes XLA ran them in
    float32 on converted copies)."""
    rng = np.random.default_rng(2)
    f = lambda *s: jnp.asarray(rng.normal(size=s), jnp.float32)  # noqa: E731
    q = f(2, 1, 12, 2, 8)  # (scenes, sequences, tokens, heads, dh)
    probs_enc = jax.nn.softmax(f(2, 1, 2, 12, 12), axis=-1)

    def encoder(q, p):
        logits = attention_logits(q, q, jnp.bfloat16)
        return jnp.sum(jnp.tanh(logits)) + jnp.sum(jnp.tanh(attention_mix(p, q, jnp.bfloat16)))

    fn = jax.value_and_grad(encoder, argnums=(0, 1))
    text = jax.jit(jax.vmap(fn)).lower(q, probs_enc).compile().as_text()
    dots = _dot_operand_dtypes(text)
    assert dots and all(d == ("bf16", "bf16") for d in dots), dots


@pytest.mark.parametrize("kernel", ["attention_logits", "attention_mix"])
def test_bfloat16_attention_matmul_equals_reference(kernel):
    """The encoder attention's bf16 batched-matmul form: forward and gradients equal the
    reference's bf16 einsum under vmap over scenes."""
    rng = np.random.default_rng(6)
    lhs_shape = (2, 3, 10, 2, 4) if kernel == "attention_logits" else (2, 3, 2, 10, 10)
    a = jnp.asarray(rng.normal(size=lhs_shape), jnp.float32)
    b = jnp.asarray(rng.normal(size=(2, 3, 10, 2, 4)), jnp.float32)
    plain = lambda x, y: getattr(reference, kernel)(x, y, jnp.bfloat16)  # noqa: E731
    mine = lambda x, y: {"attention_logits": attention_logits,  # noqa: E731
                         "attention_mix": attention_mix}[kernel](x, y, jnp.bfloat16)
    np.testing.assert_allclose(np.asarray(jax.vmap(mine)(a, b)),
                               np.asarray(jax.vmap(plain)(a, b)), rtol=1e-5, atol=1e-5)
    loss = lambda mm: lambda x, y: jnp.sum(jnp.tanh(jax.vmap(mm)(x, y)))  # noqa: E731
    got = jax.jit(jax.grad(loss(mine), argnums=(0, 1)))(a, b)
    want = jax.grad(loss(plain), argnums=(0, 1))(a, b)
    for g, e in zip(got, want):
        scale = float(jnp.max(jnp.abs(e)))
        np.testing.assert_allclose(np.asarray(g) / scale, np.asarray(e) / scale, atol=3e-2)


def _split_and_merged(src, dst):
    """Whether the reshape src -> dst (dims tuples) both splits an axis and merges axes."""
    def merges_only(a, b):  # every dim of b a product of consecutive dims of a
        i = 0
        for d in b:
            p = 1
            while p < d and i < len(a):
                p *= a[i]
                i += 1
            if p != d:
                return False
        return True
    src, dst = [d for d in src if d != 1], [d for d in dst if d != 1]
    return not merges_only(src, dst) and not merges_only(dst, src)


def _parameter_reshapes(text):
    """(parameter dims, bitcast dims) for every bitcast of a fused computation's parameter."""
    params = {name: tuple(int(d) for d in dims.split(",") if d)
              for name, dims in re.findall(r"%(param_[\w.\-]+) = \w+\[([\d,]*)\]", text)}
    return [(params[src], tuple(int(d) for d in dims.split(",") if d))
            for dims, src in re.findall(r"= \w+\[([\d,]*)\]\S* bitcast\(%(param_[\w.\-]+)\)", text)
            if src in params]


def test_split_and_merged_helper():
    assert _split_and_merged((16, 10, 30, 8, 256), (2, 19200, 256))
    assert not _split_and_merged((16, 10, 30, 8, 256), (16, 2400, 256))
    assert not _split_and_merged((38400, 256), (2, 19200, 256))
    assert not _split_and_merged((1, 4, 6), (24,))


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA:CPU's loop emitter")
@pytest.mark.parametrize("k,n", [(16, 64), (64, 16)])
def test_bfloat16_weight_gradient_copy_reads_its_input_by_merging_axes(k, n):
    """The reason for _rows_transposed: under vmap the transposed copy of the weight
    gradient reads the (batch, ..., F) operand through a reshape that only merges axes.
    Folding all rows first and then splitting them, (4, 5, 6, F) read as (2, 60, F), made
    XLA:CPU's loop emitter ~10x slower on that copy (the reference training step had 1.2 s
    of such copies on one core)."""
    rng = np.random.default_rng(4)
    x, g = _bf16(rng.normal(size=(4, 5, 6, k))), _bf16(rng.normal(size=(4, 5, 6, n)))
    fn = jax.vmap(weight_gradient, in_axes=(0, 0, None), out_axes=None)
    text = jax.jit(fn).lower(x, g, jnp.zeros((k, n))).compile().as_text()
    reshapes = _parameter_reshapes(text)
    assert reshapes and not [r for r in reshapes if _split_and_merged(*r)], reshapes
    want = jnp.einsum("abck,abcn->kn", x.astype(jnp.float32), g.astype(jnp.float32))
    np.testing.assert_allclose(np.asarray(jax.jit(fn)(x, g, jnp.zeros((k, n)))),
                               np.asarray(want), rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("shape", [(3, 4, 5, 8), (1, 6, 8), (8,)])
def test_bfloat16_weight_gradient_of_many_axes_equals_contraction(shape):
    """Unbatched inputs with several leading axes (and a vector): the sum over all of them."""
    rng = np.random.default_rng(len(shape))
    x = _bf16(rng.normal(size=shape))
    g = _bf16(rng.normal(size=shape[:-1] + (24,)))
    got = jax.jit(weight_gradient)(x, g, jnp.zeros((8, 24)))
    xf, gf = (jnp.reshape(a.astype(jnp.float32), (-1, a.shape[-1])) for a in (x, g))
    np.testing.assert_allclose(np.asarray(got), np.asarray(xf.T @ gf), rtol=1e-5, atol=1e-4)

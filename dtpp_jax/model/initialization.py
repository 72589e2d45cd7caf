"""The one definition of parameter initialisation (PyTorch's defaults), in two forms.

Rules:
  Linear kernel (in, out) and bias: U(-1/sqrt(in), 1/sqrt(in))          (torch_uniform(in));
  LSTM w_ih / w_hh / b_ih / b_hh: U(-1/sqrt(H), 1/sqrt(H))              (torch_uniform(H));
  LayerNorm (module names norm_*): scale 1, bias 0;
  time_embedding: N(0, TIME_EMBEDDING_STDDEV^2)                          (normal_init).
The modules declare the JAX initializers below (so `Module.init` follows the rules), and
`initialise` fills a whole parameter tree host-side by the same rules: eagerly running each
module's initializer compiles one small XLA program per parameter shape, which costs 10-40 s
on a loaded 2-core CPU. There the structure comes from `jax.eval_shape` (no compilation) and
the values from numpy, seeded by the key's data. `initialise` is not traceable: call it
outside jit/vmap (it is deterministic in the key).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

TIME_EMBEDDING_STDDEV = 1.0


def torch_bound(fan: int) -> float:
    """The bound 1/sqrt(fan) of PyTorch's default Linear / LSTM init."""
    return float(1.0 / np.sqrt(fan))


# ------------------------------------------------------------- JAX initializers (modules)


def _bucketed(draw, key, shape, dtype):
    """Draw `shape` from a 1-D sample whose length is the next power of two.

    Eager initialisation compiles one random kernel per distinct shape (slow on CPU);
    bucketing the length bounds that to a handful of kernels.
    """
    size = int(np.prod(shape))
    bucket = 1 << max(size - 1, 0).bit_length()
    return jnp.reshape(draw(key, (bucket,), dtype)[:size], shape)


def uniform_init(bound: float):
    """Initializer U(-bound, bound)."""

    def init(key, shape, dtype=jnp.float32):
        # Drawn on [0, 1) and scaled afterwards: a bound inside the random call would
        # compile one kernel per bound.
        return (2.0 * _bucketed(jax.random.uniform, key, shape, dtype) - 1.0) * bound

    return init


def normal_init(stddev: float = TIME_EMBEDDING_STDDEV):
    """Initializer N(0, stddev^2)."""

    def init(key, shape, dtype=jnp.float32):
        return stddev * _bucketed(jax.random.normal, key, shape, dtype)

    return init


def torch_uniform(fan: int):
    """PyTorch's default Linear/LSTM init: U(-torch_bound(fan), torch_bound(fan))."""
    return uniform_init(torch_bound(fan))


# ------------------------------------------------------------------ host-side tree fill


def _seed(key) -> np.random.Generator:
    """A numpy Generator seeded by a (raw or typed) JAX PRNG key's data."""
    data = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    return np.random.default_rng(np.asarray(data, np.uint32).ravel().tolist())


def _initial(path: tuple[str, ...], shape: tuple[int, ...], siblings: dict, rng) -> np.ndarray:
    name, parent = path[-1], path[-2] if len(path) > 1 else ""
    if parent.startswith("norm"):
        return np.ones(shape, np.float32) if name == "scale" else np.zeros(shape, np.float32)
    if name == "time_embedding":
        return (TIME_EMBEDDING_STDDEV * rng.standard_normal(shape)).astype(np.float32)
    if name.startswith(("w_ih_l", "w_hh_l", "b_ih_l", "b_hh_l")):
        bound = torch_bound(shape[-1] // 4)
    elif name in ("kernel", "bias"):
        bound = torch_bound(siblings["kernel"].shape[0])
    else:
        raise ValueError(f"no initialisation rule for parameter {'/'.join(path)} {shape}")
    return rng.uniform(-bound, bound, shape).astype(np.float32)


def initialise(abstract_tree, key):
    """Concrete float32 values for `abstract_tree` (nested dicts of ShapeDtypeStruct)."""
    rng = _seed(key)

    def fill(node, path):
        if not isinstance(node, dict) and hasattr(node, "shape"):
            raise TypeError(f"parameter tree leaf at {'/'.join(path)} is not inside a module")
        out = {}
        for name in sorted(node):
            child = node[name]
            if isinstance(child, dict) or not hasattr(child, "shape"):
                out[name] = fill(child, path + (name,))
            else:
                out[name] = jnp.asarray(_initial(path + (name,), tuple(child.shape), node, rng))
        return out

    return fill(dict(abstract_tree), ())

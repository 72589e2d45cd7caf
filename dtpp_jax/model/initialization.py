"""Fast host-side parameter initialisation from an abstract parameter tree.

Eagerly running each module's initializer compiles one small XLA program per parameter
shape, which costs 10-40 s on a loaded 2-core CPU. Here the structure comes from
`jax.eval_shape` (no compilation) and the values from numpy, seeded by the key's data, with
the same rules the modules' own initializers use (PyTorch's defaults):
  Linear kernel (in, out) and bias: U(-1/sqrt(in), 1/sqrt(in));
  LSTM w_ih / w_hh / b_ih / b_hh: U(-1/sqrt(H), 1/sqrt(H));
  LayerNorm (module names norm_*): scale 1, bias 0;
  time_embedding: N(0, 1).
Not traceable: call it outside jit/vmap (it is deterministic in the key).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _seed(key) -> np.random.Generator:
    """A numpy Generator seeded by a (raw or typed) JAX PRNG key's data."""
    data = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    return np.random.default_rng(np.asarray(data, np.uint32).ravel().tolist())


def _initial(path: tuple[str, ...], shape: tuple[int, ...], siblings: dict, rng) -> np.ndarray:
    name, parent = path[-1], path[-2] if len(path) > 1 else ""
    if parent.startswith("norm"):
        return np.ones(shape, np.float32) if name == "scale" else np.zeros(shape, np.float32)
    if name == "time_embedding":
        return rng.standard_normal(shape).astype(np.float32)
    if name.startswith(("w_ih_l", "w_hh_l", "b_ih_l", "b_hh_l")):
        bound = 1.0 / np.sqrt(shape[-1] // 4)
    elif name in ("kernel", "bias"):
        bound = 1.0 / np.sqrt(siblings["kernel"].shape[0])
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

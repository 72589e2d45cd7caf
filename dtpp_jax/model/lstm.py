"""Multi-layer LSTM with PyTorch's gate layout (i, f, g, o; two biases), via lax.scan.

c' = f*c + i*g, h' = o*tanh(c'); sigmoid on i, f, o and tanh on g. Zero initial state;
the encoding is the top layer's output at the last step. Several independent stacks
(the ego LSTM and the shared agent LSTM) advance in one scan, and the layers advance as a
wavefront, so the sequential depth is history length + layers - 1, not layers x steps.
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
from flax import linen as nn

from dtpp_jax.model.kernels import Numerics
from dtpp_jax.model.initialization import torch_uniform
from dtpp_jax.model.layers import add_last, matmul


class LSTMWeights(nn.Module):
    """Creates the weights of a `num_layers`-layer LSTM with `hidden` units.

    Params per layer k: w_ih_l{k} (in, 4H), w_hh_l{k} (H, 4H), b_ih_l{k}, b_hh_l{k} (4H,),
    gate blocks ordered i, f, g, o along the 4H axis (PyTorch's weight_ih_l{k} transposed).
    __call__() -> tuple of (w_ih, w_hh, b_ih, b_hh) per layer.
    """

    input_dim: int
    hidden: int
    num_layers: int

    @nn.compact
    def __call__(self):
        init = torch_uniform(self.hidden)
        layers = []
        for k in range(self.num_layers):
            fan_in = self.input_dim if k == 0 else self.hidden
            layers.append((self.param(f"w_ih_l{k}", init, (fan_in, 4 * self.hidden)),
                           self.param(f"w_hh_l{k}", init, (self.hidden, 4 * self.hidden)),
                           self.param(f"b_ih_l{k}", init, (4 * self.hidden,)),
                           self.param(f"b_hh_l{k}", init, (4 * self.hidden,))))
        return tuple(layers)


def _cell(gates, c):
    """One LSTM update from pre-activation gates (B, 4H) and cell (B, H)."""
    i, f, g, o = jnp.split(gates, 4, axis=-1)
    c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
    return jax.nn.sigmoid(o) * jnp.tanh(c), c


def run_lstms(stacks: Sequence[tuple], inputs: Sequence[jax.Array], *,
              numerics: Numerics = Numerics()) -> list[jax.Array]:
    """Run several LSTM stacks over their sequences in one scan.

    stacks[s]: the layer tuples from LSTMWeights; inputs[s]: (B_s, T, F_s) float32, the same
    T for all; numerics: the matmuls' compute dtype and kernel set.
    Returns [(B_s, H) top-layer output at the last step for each stack].
    A wavefront: in iteration i layer k advances its time step i - k, reading layer k-1's
    output of iteration i - 1, so the layers (and stacks) of one iteration are independent
    and the loop has T + layers - 1 iterations; the arithmetic per cell is the plain
    LSTM's. (Unrolling the scan fully was no faster at the reference size and took the
    tiny config's train step from 28 s to 69 s of compilation.)
    """
    steps = inputs[0].shape[1]
    depth = max(len(layers) for layers in stacks)
    # Layer 0's input projection does not depend on the recurrence: one matmul for all steps.
    projected = [jnp.swapaxes(add_last(matmul(x, layers[0][0], numerics), layers[0][2]), 0, 1)
                 for layers, x in zip(stacks, inputs)]  # (T, B_s, 4H)
    projected = [jnp.concatenate([p, jnp.zeros((depth - 1,) + p.shape[1:], p.dtype)])
                 for p in projected]  # layer 0 idles in the last depth - 1 iterations

    def step(state, xs):
        iteration, x_projs = xs
        new_state = []
        for layers, x_proj, layer_states in zip(stacks, x_projs, state):
            new_layers = []
            for k, ((w_ih, w_hh, b_ih, b_hh), (h, c)) in enumerate(zip(layers, layer_states)):
                if k == 0:
                    gates = x_proj + add_last(matmul(h, w_hh, numerics), b_hh)
                else:
                    below = layer_states[k - 1][0]  # layer k-1 at this layer's time step
                    gates = add_last(matmul(below, w_ih, numerics), b_ih) + add_last(
                        matmul(h, w_hh, numerics), b_hh)
                new_h, new_c = _cell(gates, c)
                active = (iteration >= k) & (iteration < steps + k)
                new_layers.append((jnp.where(active, new_h, h), jnp.where(active, new_c, c)))
            new_state.append(tuple(new_layers))
        return tuple(new_state), None

    init = tuple(tuple((jnp.zeros((x.shape[0], layers[0][1].shape[0]), jnp.float32),) * 2
                       for _ in layers) for layers, x in zip(stacks, inputs))
    final, _ = jax.lax.scan(step, init, (jnp.arange(steps + depth - 1), tuple(projected)))
    return [layer_states[-1][0] for layer_states in final]

"""The modules' own initializers and the host-side fill (model.initialization) follow the
same rules: each parameter a module initialises itself lies within the bound that
`initialise` uses for it, and LayerNorm starts at scale 1, bias 0."""
import jax
import jax.numpy as jnp
import numpy as np

from dtpp_jax.model import initialization
from dtpp_jax.model.layers import LayerNorm, Linear
from dtpp_jax.model.lstm import LSTMWeights


def _check_against_host_rules(params):
    host = initialization.initialise(jax.eval_shape(lambda: params), jax.random.PRNGKey(1))
    flat_own = jax.tree_util.tree_leaves_with_path(params)
    flat_host = dict(jax.tree_util.tree_leaves_with_path(host))
    for path, own in flat_own:
        own, other = np.asarray(own), np.asarray(flat_host[path])
        assert own.shape == other.shape and own.dtype == other.dtype == np.float32
        if np.all(other == other.flat[0]):  # a constant rule (LayerNorm)
            np.testing.assert_array_equal(own, other, err_msg=str(path))
        else:  # the same uniform bound: both fill most of it, neither exceeds it
            bound = max(np.max(np.abs(own)), np.max(np.abs(other)))
            assert np.max(np.abs(own)) > 0.8 * bound and np.max(np.abs(other)) > 0.8 * bound, path


def test_module_initializers_match_the_host_side_rules():
    key = jax.random.PRNGKey(0)
    linear = Linear(16).init(key, jnp.zeros((2, 24)))["params"]
    assert float(jnp.max(jnp.abs(linear["kernel"]))) <= initialization.torch_bound(24)
    _check_against_host_rules({"proj": linear})
    norm = {"norm_1": LayerNorm().init(key, jnp.zeros((2, 8)))["params"]}
    _check_against_host_rules(norm)
    lstm = {"lstm": LSTMWeights(input_dim=6, hidden=8, num_layers=2).init(key)["params"]}
    assert float(jnp.max(jnp.abs(lstm["lstm"]["w_ih_l0"]))) <= initialization.torch_bound(8)
    _check_against_host_rules(lstm)

"""Shared tiny-config training setup: one compile per test session where possible."""
import jax
import pytest

import configs
from dtpp_jax import model
from dtpp_jax.config import replace
from dtpp_jax.data.synthetic import synthetic_batch
from dtpp_jax.scene import stack
from dtpp_jax.training.optim import make_optimizer
from dtpp_jax.training.step import make_train_step


class Traced:
    """A jitted function that counts how often it is traced (i.e. compiled)."""

    def __init__(self, fn):
        self.traces = 0

        def counted(*args):
            self.traces += 1
            return fn(*args)

        self.jitted = jax.jit(counted)

    def __call__(self, *args):
        return self.jitted(*args)


@pytest.fixture(scope="session")
def tiny_cfg():
    return replace(configs.load("tiny"), **{"optim.batch_size": 4, "optim.learning_rate": 3e-3})


@pytest.fixture(scope="session")
def tiny_batches(tiny_cfg):
    """Two different synthetic batches of 4 samples (same shapes)."""
    return [stack(synthetic_batch(seed, 4)) for seed in (0, 1)]


@pytest.fixture(scope="session")
def tiny_train(tiny_cfg):
    """(params, optimizer, opt_state, traced jitted step) for the tiny config."""
    params = model.init_params(jax.random.PRNGKey(0), tiny_cfg)
    optimizer = make_optimizer(tiny_cfg.optim, steps_per_epoch=100)
    step = Traced(make_train_step(tiny_cfg, optimizer))
    return params, optimizer, optimizer.init(params), step

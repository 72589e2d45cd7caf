"""Shared test setup: strict rank promotion, float32 matmuls at full precision, fixtures."""
import jax
import numpy as np
import pytest

jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_default_matmul_precision", "highest")

from shared_data import GOLDEN, NUPLAN_DIR, SCENARIONET_DIR, require  # noqa: F401, E402


@pytest.fixture
def key():
    return jax.random.PRNGKey(0)


@pytest.fixture(scope="session")
def golden_model():
    with np.load(require(GOLDEN / "reference_model_b1.npz")) as data:
        return {k: data[k] for k in data.files}


@pytest.fixture(scope="session")
def golden_sampler():
    with np.load(require(GOLDEN / "reference_sampler.npz")) as data:
        return {k: data[k] for k in data.files}


@pytest.fixture(scope="session")
def nuplan_files():
    return sorted(require(NUPLAN_DIR).glob("*.npz"))

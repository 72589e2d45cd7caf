"""Shared test setup: strict rank promotion, float32 matmuls at full precision, fixtures."""
import os
from pathlib import Path

import jax
import numpy as np
import pytest

jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_default_matmul_precision", "highest")

SHARED = Path(os.environ.get("DTPP_SHARED", Path(__file__).resolve().parents[2] / "shared"))
GOLDEN = SHARED / "golden"
DATA = SHARED / "data"
NUPLAN_DIR = DATA / "nuplan_dtpp"
SCENARIONET_DIR = DATA / "scenarionet"


def require(path: Path) -> Path:
    """Skip (with the reason) when a shared file or folder is absent."""
    if not path.exists():
        pytest.skip(f"shared data not present: {path} (set DTPP_SHARED to its folder)")
    return path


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

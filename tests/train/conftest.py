"""A small synthetic data set on disk and a subprocess runner for the CLIs."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dtpp_jax.data import shards
from dtpp_jax.data.synthetic import synthetic_batch

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tiny_dataset")
    samples = synthetic_batch(11, 24)
    items = [(f"synthetic-{i // 2}", "synthetic", s) for i, s in enumerate(samples)]
    shards.write_dataset(items, folder, shard_size=8, val_fraction=0.25)
    return folder


@pytest.fixture(scope="session")
def jax_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("jax_cache")


@pytest.fixture
def run_cli(jax_cache):
    """Run `python -m <module> args...` from the repo root; returns CompletedProcess."""

    def run(module, *args, env=None, timeout=900):
        full_env = dict(os.environ, DTPP_JAX_CACHE=str(jax_cache), PYTHONUNBUFFERED="1",
                        **(env or {}))
        return subprocess.run([sys.executable, "-m", module, *map(str, args)], cwd=ROOT,
                              env=full_env, capture_output=True, text=True, timeout=timeout)

    return run

"""Data parallelism: one step on 2 (host) devices equals one step on 1 device, with the CPU
split by train.xla_options.set_cpu_devices (train.train --cpu-devices) and compiled as
train.train.compile_step does (one intra-op thread per device)."""
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

SCRIPT = textwrap.dedent("""
    import jax, numpy as np
    from train.xla_options import set_cpu_devices
    set_cpu_devices(2)
    from jax.sharding import Mesh
    import configs
    from dtpp_jax import model
    from dtpp_jax.config import replace
    from dtpp_jax.data.synthetic import synthetic_batch
    from dtpp_jax.scene import stack
    import optax
    from train.train import compile_step
    assert len(jax.devices()) == 2, jax.devices()
    cfg = replace(configs.load("tiny"), **{"optim.batch_size": 4})
    batch = stack(synthetic_batch(5, 4))
    # Plain SGD with rate 1: the update IS the gradient, so equal steps mean equal gradients.
    optimizer = optax.sgd(1.0)
    params = model.init_params(jax.random.PRNGKey(0), cfg)
    results = []
    for devices in (jax.devices()[:1], jax.devices()):
        mesh = Mesh(np.asarray(devices), ("data",))
        step, _, sharding = compile_step(cfg, optimizer, mesh)
        fresh = jax.tree_util.tree_map(np.array, params)
        new, _, metrics = step(fresh, optimizer.init(fresh), jax.device_put(batch, sharding),
                               jax.random.PRNGKey(1))
        update = jax.tree_util.tree_map(lambda a, b: np.asarray(a) - np.asarray(b),
                                        jax.device_get(new), params)
        results.append((update, float(metrics["loss"]), float(metrics["grad_norm"])))
    (u1, loss1, norm1), (u2, loss2, norm2) = results
    np.testing.assert_allclose(loss1, loss2, rtol=1e-5)
    np.testing.assert_allclose(norm1, norm2, rtol=1e-5)
    leaves = lambda t: jax.tree_util.tree_leaves(t)
    scale = max(float(np.max(np.abs(a))) for a in leaves(u1))
    diff = max(float(np.max(np.abs(a - b))) for a, b in zip(leaves(u1), leaves(u2)))
    assert scale > 0 and diff <= 1e-5 * scale + 1e-7, (diff, scale)
    print("max gradient difference", diff, "of", scale, "loss", loss1, loss2)
""")


@pytest.mark.slow
def test_two_device_step_equals_one_device_step(jax_cache):
    env = dict(os.environ, DTPP_JAX_CACHE=str(jax_cache))
    env.pop("XLA_FLAGS", None)
    result = subprocess.run([sys.executable, "-c", SCRIPT], cwd=Path(__file__).resolve().parents[2],
                            env=env, capture_output=True, text=True, timeout=1500)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    assert "max gradient difference" in result.stdout

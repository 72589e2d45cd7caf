"""Multi-process training: the first step of 2 processes on localhost (1 CPU device each,
gloo collectives, jax.distributed via train.train.maybe_init_distributed) equals the step
of 1 process, with every process feeding only its own rows of the global batch
(train.train.shard_batch) taken from the same on-disk data set."""
import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
# Bounds a hang; generous because the 2 cores may be shared with other work.
TIMEOUT_S = 900

# One training step; argv: data set folder, output .npz. Plain SGD with rate 1: the update IS
# the gradient, so equal updates mean equal gradients over the same global batch.
STEP_SCRIPT = textwrap.dedent("""
    import sys
    import jax, numpy as np, optax
    from train.train import (compile_step, data_mesh, enable_compilation_cache,
                             maybe_init_distributed, replicate, shard_batch)
    maybe_init_distributed()
    enable_compilation_cache()
    import configs
    from dtpp_jax import model
    from dtpp_jax.config import replace
    from dtpp_jax.data import shards
    from jax.sharding import NamedSharding, PartitionSpec
    data_dir, out = sys.argv[1], sys.argv[2]
    cfg = replace(configs.load("tiny"), **{"optim.batch_size": 4})
    dataset = shards.load_split(data_dir, "train", scene_cfg=cfg.scene)
    batch = next(shards.batches(dataset, cfg.optim.batch_size, seed=cfg.seed, epoch=0))
    optimizer = optax.sgd(1.0)
    mesh = data_mesh()
    step, _, sharding = compile_step(cfg, optimizer, mesh)
    params = model.init_params(jax.random.PRNGKey(0), cfg)
    before = jax.tree_util.tree_map(np.asarray, params)
    replicated = NamedSharding(mesh, PartitionSpec())
    params, opt_state = replicate((params, optimizer.init(params)), replicated)
    fed = shard_batch(batch, sharding)
    new, _, metrics = step(params, opt_state, fed, jax.random.PRNGKey(1))
    update = jax.tree_util.tree_map(lambda a, b: np.asarray(a) - b, new, before)
    local_rows = np.concatenate([np.asarray(s.data) for s in fed.scene.ego_past.addressable_shards])
    np.savez(out, processes=jax.process_count(), devices=mesh.size, loss=float(metrics["loss"]),
             local_ego_past=local_rows, batch_ego_past=np.asarray(batch.scene.ego_past),
             **{f"update_{i}": u for i, u in enumerate(jax.tree_util.tree_leaves(update))})
    print("step done on process", jax.process_index(), "of", jax.process_count(), flush=True)
""")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def run_all(commands: list[tuple[list[str], dict]], logs: Path, timeout_s: float) -> None:
    """Run every (argv, env) at once (output to logs/<i>.log) until all have exited. As soon
    as one fails, or after `timeout_s`, every process still running is killed (a process
    whose peer died would otherwise wait for it), and the error shows what each printed."""
    logs.mkdir(parents=True, exist_ok=True)
    paths = [logs / f"{i}.log" for i in range(len(commands))]
    procs = []
    for (argv, env), path in zip(commands, paths):
        with path.open("w") as out:
            procs.append(subprocess.Popen(argv, cwd=ROOT, env=env, stdout=out,
                                          stderr=subprocess.STDOUT))
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            codes = [proc.poll() for proc in procs]
            if all(code == 0 for code in codes) or any(code not in (None, 0) for code in codes):
                break
            time.sleep(0.2)
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    if any(proc.returncode != 0 for proc in procs):
        report = "\n".join(f"--- process {i}: rc {proc.returncode}\n{path.read_text()[-3000:]}"
                           for i, (proc, path) in enumerate(zip(procs, paths)))
        raise AssertionError(f"a process failed or ran past {timeout_s} s (killed: rc -9):\n"
                             f"{report}")


def base_env(jax_cache) -> dict:
    # LLVM's optimisation level 0 halves the compile time of the step, the test's main cost;
    # the 1- and 2-process runs compile with the same flags.
    env = dict(os.environ, DTPP_JAX_CACHE=str(jax_cache), JAX_PLATFORMS="cpu",
               PYTHONUNBUFFERED="1", XLA_FLAGS="--xla_backend_optimization_level=0")
    for name in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        env.pop(name, None)
    return env


def leaves(npz) -> list[np.ndarray]:
    count = sum(name.startswith("update_") for name in npz.files)
    return [npz[f"update_{i}"] for i in range(count)]


@pytest.mark.slow
def test_two_process_step_equals_one_process_step(tiny_dataset, jax_cache, tmp_path):
    port = free_port()
    single = tmp_path / "single.npz"
    ranks = [tmp_path / f"rank{i}.npz" for i in range(2)]
    commands = [([sys.executable, "-c", STEP_SCRIPT, str(tiny_dataset), str(single)],
                 base_env(jax_cache))]
    for rank, out in enumerate(ranks):
        env = dict(base_env(jax_cache), JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
                   JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(rank))
        commands.append(([sys.executable, "-c", STEP_SCRIPT, str(tiny_dataset), str(out)], env))
    run_all(commands, tmp_path / "logs", TIMEOUT_S)

    with np.load(single) as one, np.load(ranks[0]) as rank0, np.load(ranks[1]) as rank1:
        assert int(one["processes"]) == 1 and int(one["devices"]) == 1
        assert int(rank0["processes"]) == 2 and int(rank0["devices"]) == 2
        # Each process fed its own half of the same global batch.
        np.testing.assert_array_equal(rank0["batch_ego_past"], one["batch_ego_past"])
        np.testing.assert_array_equal(rank0["local_ego_past"], one["batch_ego_past"][:2])
        np.testing.assert_array_equal(rank1["local_ego_past"], one["batch_ego_past"][2:])
        assert not np.array_equal(rank0["local_ego_past"], rank1["local_ego_past"])
        np.testing.assert_allclose(float(rank0["loss"]), float(one["loss"]), rtol=1e-5)
        reference = leaves(one)
        scale = max(float(np.max(np.abs(u))) for u in reference)
        assert scale > 0
        for rank in (rank0, rank1):
            diff = max(float(np.max(np.abs(a - b))) for a, b in zip(leaves(rank), reference))
            assert diff <= 1e-5 * scale + 1e-7, (diff, scale)
        print("max update difference", diff, "of", scale)


def test_one_process_feeds_the_whole_batch_unchanged():
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from train.train import process_rows, shard_batch

    sharding = NamedSharding(Mesh(np.asarray(jax.devices()[:1]), ("data",)), PartitionSpec("data"))
    np.testing.assert_array_equal(process_rows(sharding, 6), np.arange(6))
    batch = {"x": np.arange(12.0).reshape(6, 2), "valid": np.arange(6) % 2 == 0}
    fed = shard_batch(batch, sharding)
    assert fed["x"].sharding == sharding
    np.testing.assert_array_equal(np.asarray(fed["x"]), batch["x"])
    np.testing.assert_array_equal(np.asarray(fed["valid"]), batch["valid"])
    with pytest.raises(ValueError, match="leading batch axis 6"):
        shard_batch({"x": batch["x"], "y": np.zeros((5, 2))}, sharding)


def test_a_malformed_process_count_is_a_clear_error(monkeypatch):
    from train.train import maybe_init_distributed

    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "127.0.0.1:1")
    monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES='two': expected an integer"):
        maybe_init_distributed()

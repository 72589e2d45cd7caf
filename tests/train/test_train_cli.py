"""train.train end to end: outputs, exact resume after SIGKILL, clear errors."""
import json

import jax
import numpy as np
import pytest

from train import train as train_cli
from train.checkpoint import CheckpointMismatchError
from train.cli_common import load_params

COMMON = ("--config", "tiny", "--set", "optim.batch_size=4", "--checkpoint-every", "2",
          "--eval-every", "3", "--log-every", "1")


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, tiny_dataset, jax_cache):
    import os
    import subprocess
    import sys

    workdir = tmp_path_factory.mktemp("run_full")
    env = dict(os.environ, DTPP_JAX_CACHE=str(jax_cache))
    result = subprocess.run([sys.executable, "-m", "train.train", *COMMON, "--data", tiny_dataset,
                             "--workdir", workdir, "--steps", "6"], env=env, capture_output=True,
                            text=True, timeout=1200)
    assert result.returncode == 0, result.stderr[-3000:]
    return workdir


@pytest.mark.slow
def test_cli_writes_metrics_checkpoints_and_curves(uninterrupted):
    rows = [json.loads(line) for line in (uninterrupted / "metrics.jsonl").read_text().splitlines()]
    train_rows = [r for r in rows if r["split"] == "train"]
    assert [r["step"] for r in train_rows] == [1, 2, 3, 4, 5, 6]
    assert any(r["split"] == "val" for r in rows)
    assert all(np.isfinite(r["loss"]) for r in train_rows)
    steps = sorted(int(p.name) for p in (uninterrupted / "checkpoints").iterdir() if p.name.isdigit())
    assert steps[-1] == 6 and len(steps) <= 3
    assert (uninterrupted / "curves.png").stat().st_size > 1000
    assert json.loads((uninterrupted / "config.json").read_text())["name"] == "tiny"


@pytest.mark.slow
def test_kill_then_resume_reaches_the_uninterrupted_parameters(uninterrupted, tiny_dataset,
                                                               run_cli, tmp_path):
    killed = run_cli("train.train", *COMMON, "--data", tiny_dataset, "--workdir", tmp_path,
                     "--steps", "6", env={"DTPP_FAULT_KILL_AT_STEP": "3"})
    assert killed.returncode == -9, killed.stderr[-2000:]  # SIGKILL after step 3 (last ckpt: 2)
    resumed = run_cli("train.train", *COMMON, "--data", tiny_dataset, "--workdir", tmp_path,
                      "--steps", "6", "--resume")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resumed from step 2" in resumed.stdout + resumed.stderr
    full, _ = load_params(str(uninterrupted))
    again, _ = load_params(str(tmp_path))
    # Same seed, same batches, same keys: the resumed run reaches the same parameters.
    for a, b in zip(jax.tree_util.tree_leaves(full), jax.tree_util.tree_leaves(again)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-6)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["split"] == "train"] == [1, 2, 3, 4, 5, 6]


def test_wrong_data_directory_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a dtpp-jax data set"):
        train_cli.main(["--config", "tiny", "--data", str(tmp_path / "nope"),
                        "--workdir", str(tmp_path / "w"), "--steps", "1"])


def test_unknown_config_key_is_a_clear_error(tiny_dataset, tmp_path):
    with pytest.raises(KeyError, match="unknown config key 'model.nope'"):
        train_cli.main(["--config", "tiny", "--set", "model.nope=1", "--data", str(tiny_dataset),
                        "--workdir", str(tmp_path), "--steps", "1"])


@pytest.mark.slow
def test_checkpoint_of_another_model_shape_is_refused(uninterrupted, tiny_dataset, tmp_path):
    import shutil

    workdir = tmp_path / "copy"
    shutil.copytree(uninterrupted, workdir)
    with pytest.raises(CheckpointMismatchError, match="does not match the model"):
        train_cli.main([*COMMON, "--set", "model.dim=48", "--data", str(tiny_dataset),
                        "--workdir", str(workdir), "--steps", "8", "--resume"])


@pytest.mark.slow
def test_cpu_devices_trains_like_one_device(uninterrupted, tiny_dataset, run_cli, tmp_path):
    # --cpu-devices 2 splits the CPU before JAX starts and shards each batch over both
    # devices: the same batches and keys give the 1-device run's losses.
    result = run_cli("train.train", *COMMON, "--data", tiny_dataset, "--workdir", tmp_path,
                     "--steps", "3", "--cpu-devices", "2", env={"XLA_FLAGS": ""})
    assert result.returncode == 0, result.stderr[-3000:]
    assert "data-parallel over 2 device(s)" in result.stdout

    def train_losses(folder):
        rows = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
        return {r["step"]: r["loss"] for r in rows if r["split"] == "train"}

    split, single = train_losses(tmp_path), train_losses(uninterrupted)
    assert sorted(split) == [1, 2, 3]
    np.testing.assert_allclose([split[s] for s in (1, 2, 3)], [single[s] for s in (1, 2, 3)],
                               rtol=1e-4)


def test_cpu_devices_must_be_positive(tiny_dataset, tmp_path):
    with pytest.raises(ValueError, match="--cpu-devices must be >= 1"):
        train_cli.main(["--config", "tiny", "--data", str(tiny_dataset), "--workdir",
                        str(tmp_path), "--steps", "1", "--cpu-devices", "0"])

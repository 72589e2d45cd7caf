"""Train DTPP: one jitted step (tree expansion + prediction + IRL loss + AdamW update).

    python -m train.train --config configs/cpu.py --data data/sumo --workdir runs/cpu \
        [--val DIR] [--steps N] [--resume] [--set model.dim=64 --set optim.learning_rate=1e-3]

--data takes one data set folder (train.make_data) or several, comma-separated: training
runs on the union of their train splits and validates on the union of their val splits.

Writes to the workdir: metrics.jsonl (one JSON object per logged step, "split" train/val),
checkpoints/ (orbax, atomic, with the config and data index), curves.png, and TensorBoard
event files when tensorboardX is installed. Runs data-parallel over all local devices
(Mesh + NamedSharding over the batch axis); multi-host when JAX_COORDINATOR_ADDRESS,
JAX_NUM_PROCESSES and JAX_PROCESS_ID are set (jax.distributed). --cpu-devices N splits one
CPU into N devices (train.xla_options.set_cpu_devices) so that each core trains a shard.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm import tqdm

import configs
from dtpp_jax import model
from dtpp_jax.config import Config, replace, to_dict
from dtpp_jax.data import shards
from dtpp_jax.training.optim import make_optimizer
from dtpp_jax.training.step import make_eval_step, make_train_step
from train import checkpoint
from train.allocator import use_tcmalloc
from train.xla_options import data_parallel_options, set_cpu_devices


@dataclasses.dataclass(frozen=True, kw_only=True)
class RunOptions:
    """Loop settings that are not part of the model/experiment config."""

    steps: int = 0  # 0 = epochs from the config
    eval_every: int = 200
    checkpoint_every: int = 200
    log_every: int = 10
    val_batches: int = 8
    time_limit_s: float = 0.0  # 0 = none; stop (and checkpoint) after this wall time


def init_state(cfg: Config, optimizer, key) -> dict:
    """Training state pytree: params, optimizer state, step counter, base key."""
    init_key, run_key = jax.random.split(key)
    params = model.init_params(init_key, cfg)
    return {"params": params, "opt_state": optimizer.init(params),
            "step": jnp.zeros((), jnp.int32), "key": run_key}


def abstract_state(cfg: Config, optimizer, sharding: NamedSharding | None = None) -> dict:
    """The training state's structure (jax.ShapeDtypeStruct leaves) without initialising;
    with `sharding` every leaf carries it (a restore then places the state there, as a
    multi-process run needs)."""
    from dtpp_jax.model.api import param_shapes

    params = param_shapes(cfg)
    state = {"params": params, "opt_state": jax.eval_shape(optimizer.init, params),
             "step": jax.ShapeDtypeStruct((), jnp.int32),
             "key": jax.eval_shape(lambda: jax.random.PRNGKey(0))}
    if sharding is None:
        return state
    return jax.tree_util.tree_map(
        lambda leaf: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=sharding), state)


def data_mesh() -> Mesh:
    """A 1-D mesh over every device (all hosts), axis 'data'."""
    return Mesh(np.asarray(jax.devices()), ("data",))


def compile_step(cfg: Config, optimizer, mesh: Mesh, *, options: dict | None = None):
    """The jitted, donated, data-parallel train step and an eval step, and the batch
    sharding. `options`: more jax.jit compiler_options for the train step (beside
    train.xla_options.data_parallel_options for the mesh's local devices)."""
    replicated = NamedSharding(mesh, PartitionSpec())
    batched = NamedSharding(mesh, PartitionSpec("data"))
    step = jax.jit(make_train_step(cfg, optimizer),
                   in_shardings=(replicated, replicated, batched, replicated),
                   out_shardings=(replicated, replicated, replicated), donate_argnums=(0, 1),
                   compiler_options={**(options or {}),
                                     **data_parallel_options(len(mesh.local_devices))})
    evaluate = jax.jit(make_eval_step(cfg), in_shardings=(replicated, batched, replicated),
                       out_shardings=replicated)
    return step, evaluate, batched


def enable_compilation_cache() -> None:
    """Persist compiled programs across runs (DTPP_JAX_CACHE, default ~/.cache/dtpp_jax/xla):
    a resumed or repeated run starts in seconds instead of recompiling."""
    folder = os.environ.get("DTPP_JAX_CACHE", str(Path.home() / ".cache" / "dtpp_jax" / "xla"))
    if folder:
        jax.config.update("jax_compilation_cache_dir", folder)


def maybe_init_distributed() -> None:
    """Join a multi-process run when JAX_COORDINATOR_ADDRESS (host:port of process 0) and
    JAX_NUM_PROCESSES are set, with this process's JAX_PROCESS_ID (0..N-1; unset only where
    jax.distributed detects it, e.g. SLURM). Cross-process CPU collectives use gloo (jax's
    default). Call before the first JAX computation; a second call does nothing."""
    if not (os.environ.get("JAX_COORDINATOR_ADDRESS") and os.environ.get("JAX_NUM_PROCESSES")):
        return
    if jax.distributed.is_initialized():
        return
    # jax reads only the coordinator address from the environment.
    jax.distributed.initialize(num_processes=_int_env("JAX_NUM_PROCESSES"),
                               process_id=_int_env("JAX_PROCESS_ID"))


def _int_env(name: str) -> int | None:
    value = os.environ.get(name)
    if value is None or value == "":
        return None
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"environment variable {name}={value!r}: expected an integer") from None


def process_rows(sharding: NamedSharding, batch_size: int) -> np.ndarray:
    """The rows of a global batch of `batch_size` that this process's devices hold, in the
    order jax.make_array_from_process_local_data expects (ascending):
    (batch_size * local devices / all devices,) int; one process: arange(batch_size)."""
    bounds = {index[0].indices(batch_size)
              for index in sharding.addressable_devices_indices_map((batch_size,)).values()}
    return np.concatenate([np.arange(*b) for b in sorted(bounds)])


def replicate(tree, sharding: NamedSharding):
    """A pytree of arrays (the same values in every process) -> copies on `sharding`. Goes
    through host memory: jax.device_put of an array committed to one device onto a sharding
    over several processes gives an array whose addressable shards cannot be read, so orbax
    cannot save it."""
    return jax.device_put(jax.device_get(tree), sharding)


def shard_batch(batch, sharding: NamedSharding):
    """A global batch (pytree of host arrays [B, ...], the same in every process) -> jax
    Arrays [B, ...] sharded over the batch axis. Each process feeds only its own rows
    (process_rows), so over N processes the global batch is the 1-process batch."""
    leaves = jax.tree_util.tree_leaves(batch)
    batch_size = leaves[0].shape[0]
    if any(leaf.shape[:1] != (batch_size,) for leaf in leaves):
        raise ValueError(f"batch leaves must share the leading batch axis {batch_size}: "
                         f"{[leaf.shape for leaf in leaves]}")
    rows = process_rows(sharding, batch_size)
    local = jax.tree_util.tree_map(lambda x: np.asarray(x)[rows], batch)
    global_shapes = jax.tree_util.tree_map(lambda x: (batch_size, *x.shape[1:]), batch)
    return jax.make_array_from_process_local_data(sharding, local, global_shapes)


class MetricsLog:
    """metrics.jsonl (+ TensorBoard when tensorboardX is importable). With enabled=False
    (every process but the first of a multi-process run) nothing is written."""

    def __init__(self, workdir: Path, *, enabled: bool = True):
        self.path = workdir / "metrics.jsonl"
        self.enabled = enabled
        self.writer = None
        if not enabled:
            return
        try:
            from tensorboardX import SummaryWriter

            self.writer = SummaryWriter(str(workdir / "tensorboard"))
        except ImportError:
            pass

    def write(self, step: int, split: str, metrics: dict[str, Any]) -> None:
        if not self.enabled:
            return
        row = {"step": step, "split": split, "time": time.time(),
               **{k: float(v) for k, v in metrics.items()}}
        with self.path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        if self.writer is not None:
            for k, v in metrics.items():
                self.writer.add_scalar(f"{split}/{k}", float(v), step)

    def truncate_after(self, step: int) -> None:
        """Drop rows logged after `step` (a resumed run rewrites them)."""
        if not self.enabled or not self.path.exists():
            return
        rows = [line for line in self.path.read_text().splitlines()
                if line and json.loads(line)["step"] <= step]
        self.path.write_text("".join(r + "\n" for r in rows))


def evaluate_split(evaluate, params, dataset, batch_size: int, max_batches: int, key,
                   sharding) -> dict[str, float]:
    """Mean of eval metrics over the first `max_batches` batches (fixed order).

    The batch shrinks to the split's size (a multiple of the device count) when the
    validation split is smaller than one training batch."""
    devices = sharding.mesh.size
    batch_size = min(batch_size, len(dataset) // devices * devices)
    if batch_size == 0:
        return {}
    totals: dict[str, float] = {}
    count = 0
    for b, batch in enumerate(shards.batches(dataset, batch_size, seed=0, epoch=0)):
        if b >= max_batches:
            break
        metrics = jax.device_get(evaluate(params, shard_batch(batch, sharding), key))
        for k, v in metrics.items():
            totals[k] = totals.get(k, 0.0) + float(v)
        count += 1
    return {k: v / max(count, 1) for k, v in totals.items()}


def train(cfg: Config, data_dir: str, workdir: str, *, val_dir: str | None = None,
          resume: bool = False, options: RunOptions = RunOptions()) -> dict:
    """Run training; returns the final train/val metrics. See the module docstring."""
    maybe_init_distributed()
    workdir_path = Path(workdir)
    workdir_path.mkdir(parents=True, exist_ok=True)
    train_set = shards.load_splits(data_dir, "train", scene_cfg=cfg.scene)
    val_set = _load_val(val_dir or data_dir, cfg)
    batch_size = cfg.optim.batch_size
    mesh = data_mesh()
    if batch_size % mesh.size:
        raise ValueError(f"batch size {batch_size} is not divisible by {mesh.size} devices")
    steps_per_epoch = max(len(train_set) // batch_size, 1)
    total_steps = options.steps or cfg.optim.max_steps or cfg.optim.epochs * steps_per_epoch
    optimizer = make_optimizer(cfg.optim, steps_per_epoch)
    step_fn, eval_fn, batch_sharding = compile_step(cfg, optimizer, mesh)
    replicated = NamedSharding(mesh, PartitionSpec())
    mngr = checkpoint.manager(workdir_path / "checkpoints")
    state = init_state(cfg, optimizer, jax.random.PRNGKey(cfg.seed))
    # Every process saves checkpoints (orbax coordinates them); only the first writes logs.
    primary = jax.process_index() == 0
    log = MetricsLog(workdir_path, enabled=primary)
    record = {"config": to_dict(cfg), "data_index": train_set.index, "data_dir": str(data_dir)}
    start = 0
    if resume and checkpoint.latest_step(mngr) is not None:
        state, _ = checkpoint.restore(mngr, abstract_state(cfg, optimizer, replicated))
        start = int(state["step"])
        log.truncate_after(start)
        print(f"resumed from step {start} in {mngr.directory}")
    elif not resume and primary and log.path.exists():
        log.path.unlink()
    if primary:
        (workdir_path / "config.json").write_text(json.dumps(to_dict(cfg), indent=2))
    started, last = time.perf_counter(), {}
    # Commit the state to its sharding once, so the first and later calls (which see the
    # step's own outputs) share one compiled program.
    params, opt_state, base_key = replicate(
        (state["params"], state["opt_state"], state["key"]), replicated)
    print(f"data-parallel over {mesh.size} device(s): {[str(d) for d in mesh.devices.flat]}",
          flush=True)
    progress = TrainingProgress(cfg.name, total_steps, start, options.time_limit_s)
    step, out_of_time = start, False
    while step < total_steps:
        epoch, offset = divmod(step, steps_per_epoch)
        for batch in shards.batches(train_set, batch_size, seed=cfg.seed, epoch=epoch,
                                    start_batch=offset):
            key = jax.random.fold_in(base_key, step)
            params, opt_state, metrics = step_fn(params, opt_state,
                                                 shard_batch(batch, batch_sharding), key)
            step += 1
            if step % options.log_every == 0 or step == total_steps:
                last = jax.device_get(metrics)
                log.write(step, "train", last)
                progress.loss = float(last["loss"])
            progress.update(step)
            if val_set is not None and (step % options.eval_every == 0 or step == total_steps):
                val = evaluate_split(eval_fn, params, val_set, batch_size, options.val_batches,
                                     jax.random.PRNGKey(0), batch_sharding)
                if val:
                    log.write(step, "val", val)
                last = {**last, **{f"val/{k}": v for k, v in val.items()}}
            out_of_time = (options.time_limit_s > 0
                           and time.perf_counter() - started > options.time_limit_s)
            if step % options.checkpoint_every == 0 or step == total_steps or out_of_time:
                # Replicated like the parameters: orbax saves only global arrays.
                state = {"params": params, "opt_state": opt_state,
                         "step": replicate(np.int32(step), replicated), "key": base_key}
                checkpoint.save(mngr, step, state, {**record, "step": step})
            if os.environ.get("DTPP_FAULT_KILL_AT_STEP") == str(step):
                os.kill(os.getpid(), signal.SIGKILL)  # fault injection for the resume test
            if step >= total_steps or out_of_time:
                break
        if out_of_time:
            print(f"time limit reached after {step} steps")
            break
    progress.close()
    if primary:
        plot_curves(log.path, workdir_path / "curves.png")
    return {k: float(v) for k, v in last.items()}


class TrainingProgress:
    """The training progress bar: with a time limit its total is the time budget (s) and the
    steps are shown beside it; without one, steps of the step total."""

    def __init__(self, name: str, total_steps: int, start_step: int, time_limit_s: float):
        self.timed, self.loss, self.began = time_limit_s > 0, None, time.perf_counter()
        if self.timed:
            self.bar = tqdm(total=round(time_limit_s), desc=f"train {name} (time budget)",
                            unit="s", bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} s "
                            "[{elapsed}<{remaining}{postfix}]")
        else:
            self.bar = tqdm(total=total_steps, initial=start_step, desc=f"train {name}",
                            unit="step")

    def update(self, step: int) -> None:
        """Called after every step with the number of steps done."""
        postfix = {} if self.loss is None else {"loss": f"{self.loss:.3f}"}
        if self.timed:
            elapsed = min(round(time.perf_counter() - self.began), self.bar.total)
            self.bar.update(elapsed - self.bar.n)
            self.bar.set_postfix(step=step, **postfix, refresh=False)
        else:
            self.bar.update(step - self.bar.n)
            self.bar.set_postfix(**postfix, refresh=False)

    def close(self) -> None:
        self.bar.close()


def _load_val(directory: str, cfg: Config):
    try:
        return shards.load_splits(directory, "val", scene_cfg=cfg.scene)
    except ValueError as err:
        if "no samples in split" in str(err):
            print(f"note: {directory} has no validation split; skipping validation")
            return None
        raise


def plot_curves(metrics_path: Path, out_png: Path) -> None:
    """Training / validation curves of the main metrics as one PNG."""
    if not metrics_path.exists():
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in metrics_path.read_text().splitlines() if line]
    names = ["loss", "stage1/irl_accuracy", "plan/ade", "prediction/ade"]
    fig, axes = plt.subplots(1, len(names), figsize=(4 * len(names), 3.2))
    for ax, name in zip(axes, names):
        for split, style in (("train", "-"), ("val", "o-")):
            pts = [(r["step"], r[name]) for r in rows if r["split"] == split and name in r
                   and math.isfinite(r[name])]
            if pts:
                ax.plot(*zip(*pts), style, label=split, markersize=3)
        ax.set_title(name)
        ax.set_xlabel("step")
        ax.legend()
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", required=True, help="preset name or configs/<name>.py")
    parser.add_argument("--data", required=True,
                        help="data set folder(s) (train.make_data), comma-separated to train on "
                        "their union")
    parser.add_argument("--val", help="validation data set folder(s) (default: the val splits "
                        "of --data)")
    parser.add_argument("--workdir", required=True)
    parser.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    parser.add_argument("--steps", type=int, default=0)
    parser.add_argument("--eval-every", type=int, default=200)
    parser.add_argument("--checkpoint-every", type=int, default=200)
    parser.add_argument("--log-every", type=int, default=10)
    parser.add_argument("--time-limit", type=float, default=0.0, help="minutes (0 = none)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="config override, e.g. --set optim.batch_size=8 (repeatable)")
    parser.add_argument("--cpu-devices", type=int, default=1,
                        help="split the CPU into N XLA devices and train data-parallel over "
                             "them, one intra-op thread each (the batch size must divide; "
                             "2 on the 2-core machine: reference bf16 step x0.92-0.97)")
    return parser.parse_args(argv)


def parse_overrides(items) -> dict[str, str]:
    """--set KEY=VALUE items -> {KEY: VALUE} (values parsed later by config.replace);
    SystemExit naming an item without '='."""
    overrides = {}
    for item in items:
        if "=" not in item:
            raise SystemExit(f"--set {item!r}: expected KEY=VALUE")
        key, value = item.split("=", 1)
        overrides[key] = value
    return overrides


def config_from_args(args: argparse.Namespace) -> Config:
    return replace(configs.load(args.config), **parse_overrides(args.set))


def main(argv=None) -> None:
    args = parse_args(argv)
    set_cpu_devices(args.cpu_devices)  # before the first JAX computation
    maybe_init_distributed()  # before configs.load, which asks jax for its backend
    enable_compilation_cache()
    cfg = config_from_args(args)
    options = RunOptions(steps=args.steps, eval_every=args.eval_every,
                         checkpoint_every=args.checkpoint_every, log_every=args.log_every,
                         time_limit_s=args.time_limit * 60)
    final = train(cfg, args.data, args.workdir, val_dir=args.val, resume=args.resume,
                  options=options)
    print(json.dumps(final, indent=2))


if __name__ == "__main__":
    use_tcmalloc()
    main()

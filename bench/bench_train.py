"""Training-step benchmark: wall time of one jitted make_train_step call at batch B.

    python -m bench.bench_train [--configs reference,cpu] [--dtypes float32,bfloat16]
                                [--batch 16] [--xla default,individual_dot]
                                [--set model.attention_dropout=false] [--devices 1,2]
                                [--rounds 3] [--out FILE]

The batch is the shared nuPlan samples repeated to B when present (../shared/data/
nuplan_dtpp), else B synthetic samples (dtpp_jax.data.synthetic). The step is
dtpp_jax.training.step.make_train_step with dtpp_jax.training.optim.make_optimizer, jitted
(no donation), each step fed the previous step's params and state; --devices N (> 1) splits
the CPU into N XLA devices (train.xla_options.set_cpu_devices) and also times the step
data-parallel over them as train.train --cpu-devices N compiles it (train.train.compile_step,
donated; "devices" in each run).
Reports the median over repeats after warm-up, samples/s, compile time, the step's FLOPs
(XLA cost analysis) and GFLOP/s beside the machine's matmul peak measured in the same run,
and memory: the step's argument/output/temporary buffers (XLA memory analysis; one device's
for a data-parallel step) and the process's peak RSS (which grows over the run: each
config's figure includes the ones before). After the sweep, --rounds R times every
variant's step again, in turn, R times ("interleaved_step": medians and per-round ratios to
the first variant, which the VM's drifts reach alike; 0 skips it). Prints JSON.
"""
from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from bench.common import (config_sweep, emit, interleaved, print_interleaved,
                          result_header, time_call)
from dtpp_jax import model
from dtpp_jax.config import replace
from dtpp_jax.scene import stack
from dtpp_jax.training.optim import make_optimizer
from dtpp_jax.training.step import make_train_step
from train.allocator import use_tcmalloc
from train.train import compile_step, parse_overrides
from train.xla_options import compiler_options, set_cpu_devices

SHARED = Path(__file__).resolve().parents[2] / "shared"


def bench_batch(cfg, batch: int):
    """(Sample with leading [batch], source name): real nuPlan samples repeated, else synthetic."""
    files = sorted((SHARED / "data" / "nuplan_dtpp").glob("*.npz"))
    if files:
        from dtpp_jax.data.nuplan import load_nuplan_npz

        samples = [load_nuplan_npz(f, cfg=cfg.scene, planner_cfg=cfg.planner).sample
                   for f in files]
        return stack([samples[i % len(samples)] for i in range(batch)]), "nuplan"
    from dtpp_jax.data.synthetic import synthetic_batch

    return stack(synthetic_batch(0, batch, scene_cfg=cfg.scene)), "synthetic"


def jit_step(cfg, optimizer, xla: str, devices: int):
    """The jitted train step on one device (no donation), or as train.train runs it
    data-parallel over the first `devices` ones (train.train.compile_step: batch sharded,
    parameters replicated and donated). Returns (jitted step, a function placing (params,
    opt_state, samples, key) for it)."""
    if devices == 1:
        step = jax.jit(make_train_step(cfg, optimizer), compiler_options=compiler_options(xla))
        return step, lambda *args: args
    if len(jax.devices()) < devices:
        raise SystemExit(f"--devices {devices}: only {len(jax.devices())} devices")
    mesh = Mesh(np.asarray(jax.devices()[:devices]), ("data",))
    step, _, batched = compile_step(cfg, optimizer, mesh, options=compiler_options(xla))
    replicated = NamedSharding(mesh, PartitionSpec())

    def place(params, opt_state, samples, key):
        return (jax.device_put(params, replicated), jax.device_put(opt_state, replicated),
                jax.device_put(samples, batched), jax.device_put(key, replicated))

    return step, place


def step_timing(cfg, batch: int, repeats: int, xla: str, calls: dict | None = None,
                name: str = "", devices: int = 1) -> dict:
    """Compile and time one training step for `cfg` at `batch` samples (on `devices` devices,
    see jit_step); registers the warm step as calls[name] when `calls` is given (for
    bench.common.interleaved)."""
    if batch % devices:
        raise SystemExit(f"batch {batch} is not divisible by {devices} devices")
    params = model.init_params(jax.random.PRNGKey(0), cfg)
    optimizer = make_optimizer(cfg.optim, steps_per_epoch=1000)
    opt_state = optimizer.init(params)
    samples, source = bench_batch(cfg, batch)
    samples = jax.tree_util.tree_map(jnp.asarray, samples)
    step, place = jit_step(cfg, optimizer, xla, devices)
    key = jax.random.PRNGKey(1)
    params, opt_state, samples, key = place(params, opt_state, samples, key)
    start = time.perf_counter()
    compiled = step.lower(params, opt_state, samples, key).compile()
    compile_s = time.perf_counter() - start
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    # XLA counts one device's partition of a sharded step: the whole step is N of them.
    flops = devices * float(cost.get("flops", 0.0)) if cost else 0.0
    state = {"params": params, "opt": opt_state}

    def run():
        # Feed each step's outputs to the next, as a training loop does.
        state["params"], state["opt"], metrics = compiled(state["params"], state["opt"],
                                                          samples, key)
        return metrics["loss"]

    timing = time_call(run, repeats=repeats, warmup=1)
    loss = float(run())
    if calls is not None:
        calls[name] = run
    return {"batch": batch, "devices": devices, "data": source, "xla": xla,
            "compile_s": compile_s,
            "gflop_per_step": flops / 1e9,
            "gflops_achieved": flops / (timing["median_ms"] * 1e-3) / 1e9,
            "samples_per_s": batch / (timing["median_ms"] * 1e-3),
            **step_memory(compiled), "loss_finite": bool(np.isfinite(loss)), **timing}


def step_memory(compiled) -> dict:
    """The step's device memory (XLA's buffer assignment: arguments, outputs, temporaries)
    and this process's peak resident memory so far (MiB)."""
    out = {"process_peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    analysis = compiled.memory_analysis()
    if analysis is not None:
        for name in ("argument", "output", "temp"):
            out[f"step_{name}_mib"] = getattr(analysis, f"{name}_size_in_bytes") / 2**20
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--configs", default="reference,cpu")
    parser.add_argument("--dtypes", default="float32,bfloat16")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--xla", default="default",
                        help="comma list of train.xla_options.COMPILER_OPTIONS presets")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="config override for every run, e.g. --set "
                             "model.attention_dropout=false (repeatable)")
    parser.add_argument("--devices", default="1",
                        help="comma list of device counts; N > 1 times the step data-parallel "
                             "over N XLA:CPU devices (the CPU split with jax_num_cpu_devices)")
    parser.add_argument("--rounds", type=int, default=3,
                        help="interleaved rounds of the step over all variants")
    parser.add_argument("--out")
    args = parser.parse_args(argv)
    overrides = parse_overrides(args.set)
    device_counts = [int(n) for n in args.devices.split(",")]
    set_cpu_devices(max(device_counts))  # before the first JAX computation
    result = result_header()
    calls = {}
    for name, dtype, xla, cfg in config_sweep(args.configs, args.dtypes, args.xla):
        cfg = replace(cfg, **overrides)
        for devices in device_counts:
            label = f"{name}/{dtype}/{xla}" + (f"/{devices} devices" if devices > 1 else "")
            run = {"config": name, "compute_dtype": dtype,
                   "resolved_compute_dtype": cfg.model.compute_dtype,
                   "kernels": cfg.model.kernels, "overrides": overrides,
                   **step_timing(cfg, args.batch, args.repeats, xla, calls, label, devices)}
            result["runs"].append(run)
            print(f"{label}: train step {run['median_ms']:.0f} ms "
                  f"({run['gflops_achieved']:.0f} GFLOP/s)", flush=True)
    if args.rounds > 0:
        result["interleaved_step"] = interleaved(calls, rounds=args.rounds, repeats=1)
        print_interleaved(result["interleaved_step"], decimals=0)
    emit(result, args.out)


if __name__ == "__main__":
    use_tcmalloc()
    main()

"""Model latency on this machine: jitted encode, decode + cost for stage 1 (T=30) and
stage 2 (T=80), M=30 branches, per preset, compute dtype and kernel set.

    .venv/bin/python -m bench.bench_model [--repeats 7] [--presets reference,cpu]
        [--dtypes auto,float32,bfloat16] [--kernels auto,reference,xla_cpu]

Prints one JSON object: the machine (CPU model, its flags of interest, what 'auto' picks
here), then milliseconds (median over repeats, after a warm-up call) per
preset/dtype/kernels, with the resolved dtype and kernel set, plus their sum
`model_step_ms` (encode + both stages: the model's share of one planning step).
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

import configs
from dtpp_jax import config as config_lib
from dtpp_jax import model
from bench.common import machine, print_machine
from dtpp_jax.model.kernels import resolve_config
from dtpp_jax.scene import Scene
from train.allocator import use_tcmalloc


def synthetic_scene(cfg: config_lib.Config, seed: int = 0) -> Scene:
    """A scene of random values with every entity valid (timings do not depend on values)."""
    s = cfg.scene
    rng = np.random.default_rng(seed)
    f = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    ones = lambda *shape: np.ones(shape, bool)  # noqa: E731
    return Scene(ego_past=f(s.history_steps, 7), agents_past=f(s.num_agents, s.history_steps, 11),
                 agents_past_valid=ones(s.num_agents, s.history_steps),
                 agents_valid=ones(s.num_agents), lanes=f(s.num_lanes, s.lane_points, 7),
                 lanes_valid=ones(s.num_lanes, s.lane_points),
                 crosswalks=f(s.num_crosswalks, s.crosswalk_points, 3),
                 crosswalks_valid=ones(s.num_crosswalks, s.crosswalk_points),
                 route_lanes=f(s.num_route_lanes, s.route_points, 3),
                 route_lanes_valid=ones(s.num_route_lanes, s.route_points),
                 paths=f(s.num_paths, s.path_samples, 4), paths_valid=ones(s.num_paths, s.path_samples),
                 speed_limit=np.float32(15.0))


def median_ms(fn, *args, repeats: int) -> float:
    """Median wall time of fn(*args) in ms after one warm-up (compile) call."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def bench_preset(name: str, dtype: str, kernels: str, repeats: int, branches: int = 30) -> dict:
    cfg = resolve_config(config_lib.replace(configs.load(name), **{
        "model.compute_dtype": dtype, "model.kernels": kernels}))
    params = model.init_params(jax.random.PRNGKey(0), cfg)
    scene = jax.tree_util.tree_map(jnp.asarray, synthetic_scene(cfg))
    encode = jax.jit(lambda p, s: model.encode(p, s, cfg=cfg))
    encoding = encode(params, scene)

    def stage(p, e, s, tree, valid):
        predictions = model.decode(p, e, s, tree, valid, cfg=cfg)
        return model.branch_cost(p, e, s, tree, predictions, valid, cfg=cfg).scores

    stage_fn = jax.jit(stage)
    rng = np.random.default_rng(1)
    valid = jnp.ones((branches,), bool)
    out = {"compute_dtype": cfg.model.compute_dtype, "kernels": cfg.model.kernels,
           "params": model.count_params(params),
           "encode_ms": median_ms(encode, params, scene, repeats=repeats)}
    for label, steps in (("stage1", 30), ("stage2", 80)):
        tree = jnp.asarray(rng.normal(size=(branches, steps, 6)).astype(np.float32))
        out[f"{label}_decode_cost_ms"] = median_ms(stage_fn, params, encoding, scene, tree, valid,
                                                   repeats=repeats)
    out["model_step_ms"] = (out["encode_ms"] + out["stage1_decode_cost_ms"]
                            + out["stage2_decode_cost_ms"])
    return {k: round(v, 2) if isinstance(v, float) else v for k, v in out.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--presets", default="reference,cpu")
    parser.add_argument("--dtypes", default="auto,float32,bfloat16")
    parser.add_argument("--kernels", default="auto")
    args = parser.parse_args()
    facts = machine()
    print_machine(facts)
    results = {"machine": facts, "repeats": args.repeats, "branches": 30, "results": {}}
    for name in args.presets.split(","):
        for dtype in args.dtypes.split(","):
            for kernels in args.kernels.split(","):
                results["results"][f"{name}/{dtype}/{kernels}"] = bench_preset(
                    name, dtype, kernels, args.repeats)
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    use_tcmalloc()
    main()

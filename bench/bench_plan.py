"""Planning benchmark: latency per planning step (split like the paper's runtime table:
encode, expand, predict, expand, predict, total) at batch 1, and batched throughput.

    python -m bench.bench_plan [--configs reference,cpu] [--dtypes float32,bfloat16]
                               [--batches 16,64] [--out bench_plan.json]

Inputs: the shared nuPlan scene when present (../shared/data/nuplan_dtpp), else a synthetic
scene. Every stage is a separately jitted function on precomputed inputs; `total` is the
whole jitted plan(). Includes the machine's matmul peak (f32, bf16) measured in the same run.
"""
from __future__ import annotations

import argparse
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import configs
from bench.common import emit, machine, matmul_peak, time_call
from dtpp_jax import model
from dtpp_jax.config import replace
from dtpp_jax.planner.branches import first_stage_branches
from dtpp_jax.planner.plan import initial_state, plan
from dtpp_jax.planner.selection import masked_top_k
from dtpp_jax.planner.tree import second_stage_branches
from dtpp_jax.scene import stack

SHARED = Path(__file__).resolve().parents[2] / "shared"


def bench_scene(cfg):
    """A real nuPlan scene when the shared data is present, else the synthetic one."""
    files = sorted((SHARED / "data" / "nuplan_dtpp").glob("*.npz"))
    if files:
        from dtpp_jax.data.nuplan import load_nuplan_npz

        return load_nuplan_npz(files[0], cfg=cfg.scene, planner_cfg=cfg.planner).sample.scene
    from dtpp_jax.data.synthetic import synthetic_sample

    return synthetic_sample(np.random.default_rng(0), scene_cfg=cfg.scene).scene


def stage_timings(cfg, params, scene, repeats: int) -> dict:
    """Batch-1 latency of each planning stage and of the whole plan()."""
    pc = cfg.planner
    encode = jax.jit(lambda p, s: model.encode(p, s, cfg=cfg))
    enc = encode(params, scene)

    def expand1(s):
        v0, a0 = initial_state(s)
        return first_stage_branches(s.paths, s.paths_valid, v0, a0, s.speed_limit, cfg=pc)

    expand1 = jax.jit(expand1)
    first = expand1(scene)

    def predict(p, e, s, traj, valid):
        pred = model.decode(p, e, s, traj, valid, cfg=cfg)
        return pred, model.branch_cost(p, e, s, traj, pred, valid, cfg=cfg)

    predict = jax.jit(predict)
    _, cost1 = predict(params, enc, scene, first.traj, first.valid)

    def expand2(s, first, scores):
        kept, kept_valid = masked_top_k(scores, first.valid, pc.keep_nodes)
        return second_stage_branches(s.paths, s.paths_valid, first.traj[kept], kept_valid,
                                     s.speed_limit, cfg=pc)

    expand2 = jax.jit(expand2)
    second = expand2(scene, first, -cost1.cost)
    full = jax.jit(functools.partial(plan, cfg=cfg))
    out = {
        "encode": time_call(lambda: encode(params, scene), repeats=repeats),
        "expand_stage1": time_call(lambda: expand1(scene), repeats=repeats),
        "predict_stage1": time_call(lambda: predict(params, enc, scene, first.traj, first.valid),
                                    repeats=repeats),
        "expand_stage2": time_call(lambda: expand2(scene, first, -cost1.cost), repeats=repeats),
        "predict_stage2": time_call(lambda: predict(params, enc, scene, second.traj,
                                                    second.valid), repeats=repeats),
        "total": time_call(lambda: full(params, scene), repeats=repeats),
    }
    return out


def throughput(cfg, params, scene, batch: int, repeats: int) -> dict:
    scenes = stack([scene] * batch)
    batched = jax.jit(jax.vmap(functools.partial(plan, cfg=cfg), in_axes=(None, 0)))
    timing = time_call(lambda: batched(params, scenes), repeats=repeats, warmup=1)
    return {"batch": batch, "plans_per_s": batch / (timing["median_ms"] * 1e-3), **timing}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--configs", default="reference,cpu")
    parser.add_argument("--dtypes", default="float32,bfloat16")
    parser.add_argument("--batches", default="16,64")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--out")
    args = parser.parse_args(argv)
    result = {"machine": machine(), "matmul_peak": [matmul_peak(jnp.float32),
                                                    matmul_peak(jnp.bfloat16)], "runs": []}
    for name in args.configs.split(","):
        for dtype in args.dtypes.split(","):
            cfg = replace(configs.load(name), **{"model.compute_dtype": dtype})
            params = model.init_params(jax.random.PRNGKey(0), cfg)
            scene = bench_scene(cfg)
            run = {"config": name, "compute_dtype": dtype,
                   "params": model.count_params(params),
                   "latency_batch1": stage_timings(cfg, params, scene, args.repeats),
                   "throughput": [throughput(cfg, params, scene, int(b), max(args.repeats // 2, 3))
                                  for b in args.batches.split(",") if b]}
            result["runs"].append(run)
            print(f"{name}/{dtype}: total {run['latency_batch1']['total']['median_ms']:.1f} ms",
                  flush=True)
    emit(result, args.out)


if __name__ == "__main__":
    main()

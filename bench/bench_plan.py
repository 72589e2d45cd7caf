"""Planning benchmark: latency per planning step (split like the paper's runtime table:
encode, expand, predict, expand, predict, total) at batch 1, and batched throughput.

    python -m bench.bench_plan [--configs reference,cpu] [--dtypes float32,bfloat16]
                               [--batches 16,64] [--xla individual_dot,default]
                               [--rounds 5] [--agreement] [--out bench_plan.json]

Inputs: the shared nuPlan scene when present (../shared/data/nuplan_dtpp), else a synthetic
scene. Every stage is a separately jitted function on precomputed inputs; `total` is the
whole jitted plan(), also reported as GFLOP/s (XLA cost analysis). Includes the machine's
matmul peak (f32, bf16) measured in the same run. --xla picks jax.jit compiler_options presets
(train.xla_options.COMPILER_OPTIONS). After the sweep, --rounds R times every variant's
batch-1 plan() again, in turn, R times ("interleaved_total_batch1": medians and per-round ratios
to the first variant, which the VM's drifts reach alike; 0 skips it). --agreement compares bf16 with
f32 plans on the shared nuPlan scenes and synthetic ones (chosen node / child, plan and
prediction differences).
"""
from __future__ import annotations

import argparse
import functools
from pathlib import Path

import jax
import numpy as np

import configs
from bench.common import (config_sweep, emit, interleaved, print_interleaved,
                          result_header, time_call)
from dtpp_jax import model
from dtpp_jax.config import replace
from dtpp_jax.planner.branches import first_stage_branches
from dtpp_jax.planner.plan import initial_state, plan
from dtpp_jax.planner.selection import masked_top_k
from dtpp_jax.planner.tree import second_stage_branches
from dtpp_jax.scene import stack
from train.allocator import use_tcmalloc
from train.xla_options import compiler_options

SHARED = Path(__file__).resolve().parents[2] / "shared"


def bench_scene(cfg):
    """A real nuPlan scene when the shared data is present, else the synthetic one."""
    files = sorted((SHARED / "data" / "nuplan_dtpp").glob("*.npz"))
    if files:
        from dtpp_jax.data.nuplan import load_nuplan_npz

        return load_nuplan_npz(files[0], cfg=cfg.scene, planner_cfg=cfg.planner).sample.scene
    from dtpp_jax.data.synthetic import synthetic_sample

    return synthetic_sample(np.random.default_rng(0), scene_cfg=cfg.scene).scene


def stage_timings(cfg, params, scene, repeats: int, xla: str = "default",
                  calls: dict | None = None, name: str = "") -> dict:
    """Batch-1 latency of each planning stage and of the whole plan(); registers the warm
    whole-plan call as calls[name] when `calls` is given (for bench.common.interleaved)."""
    pc = cfg.planner
    options = compiler_options(xla)
    jit = functools.partial(jax.jit, compiler_options=options)
    encode = jit(lambda p, s: model.encode(p, s, cfg=cfg))
    enc = encode(params, scene)

    def expand1(s):
        v0, a0 = initial_state(s)
        return first_stage_branches(s.paths, s.paths_valid, v0, a0, s.speed_limit, cfg=pc)

    expand1 = jit(expand1)
    first = expand1(scene)

    def predict(p, e, s, traj, valid):
        pred = model.decode(p, e, s, traj, valid, cfg=cfg)
        return pred, model.branch_cost(p, e, s, traj, pred, valid, cfg=cfg)

    predict = jit(predict)
    _, cost1 = predict(params, enc, scene, first.traj, first.valid)

    def expand2(s, first, scores):
        kept, kept_valid = masked_top_k(scores, first.valid, pc.keep_nodes)
        return second_stage_branches(s.paths, s.paths_valid, first.traj[kept], kept_valid,
                                     s.speed_limit, cfg=pc)

    expand2 = jit(expand2)
    second = expand2(scene, first, -cost1.cost)
    full = jit(functools.partial(plan, cfg=cfg))
    cost = full.lower(params, scene).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost.get("flops", 0.0)) if cost else 0.0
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
    if calls is not None:
        calls[name] = lambda: full(params, scene)
    out["gflop_per_plan"] = flops / 1e9
    out["gflops_achieved"] = flops / (out["total"]["median_ms"] * 1e-3) / 1e9
    return out


def throughput(cfg, params, scene, batch: int, repeats: int, xla: str = "default") -> dict:
    """Plans per second of jit(vmap(plan)) over `batch` copies of the scene."""
    scenes = stack([scene] * batch)
    batched = jax.jit(jax.vmap(functools.partial(plan, cfg=cfg), in_axes=(None, 0)),
                      compiler_options=compiler_options(xla))
    timing = time_call(lambda: batched(params, scenes), repeats=repeats, warmup=1)
    return {"batch": batch, "plans_per_s": batch / (timing["median_ms"] * 1e-3),
            "ms_per_plan": timing["median_ms"] / batch, **timing}


def agreement_scenes(cfg, synthetic: int) -> list:
    """(name, Scene) pairs: every shared nuPlan scene, then `synthetic` synthetic ones."""
    out = []
    for path in sorted((SHARED / "data" / "nuplan_dtpp").glob("*.npz")):
        from dtpp_jax.data.nuplan import load_nuplan_npz

        out.append((path.stem, load_nuplan_npz(path, cfg=cfg.scene,
                                               planner_cfg=cfg.planner).sample.scene))
    from dtpp_jax.data.synthetic import synthetic_sample

    rng = np.random.default_rng(1)
    out += [(f"synthetic_{i}", synthetic_sample(rng, scene_cfg=cfg.scene).scene)
            for i in range(synthetic)]
    return out


def dtype_agreement(name: str, synthetic: int = 6, xla: str = "default") -> dict:
    """How often bf16 changes the chosen plan vs f32 (same params), and by how much."""
    cfgs = {d: replace(configs.load(name), **{"model.compute_dtype": d})
            for d in ("float32", "bfloat16")}
    params = model.init_params(jax.random.PRNGKey(0), cfgs["float32"])
    plans = {d: jax.jit(functools.partial(plan, cfg=c), compiler_options=compiler_options(xla))
             for d, c in cfgs.items()}
    rows = []
    for scene_name, scene in agreement_scenes(cfgs["float32"], synthetic):
        ref, low = (jax.device_get(plans[d](params, scene)) for d in ("float32", "bfloat16"))
        first_valid = np.asarray(ref.tree.first_stage.valid)
        first_pred = np.abs(np.asarray(ref.tree.first_aux.predictions)
                            - np.asarray(low.tree.first_aux.predictions))[first_valid]
        same_tree = bool(np.array_equal(ref.tree.kept_index, low.tree.kept_index))
        second_valid = np.asarray(ref.tree.second_stage.valid)
        second_pred = (np.abs(np.asarray(ref.tree.second_aux.predictions)
                              - np.asarray(low.tree.second_aux.predictions))[second_valid]
                       if same_tree else np.zeros((0,)))
        score_diff = np.abs(np.asarray(ref.tree.first_scores)
                            - np.asarray(low.tree.first_scores))[first_valid]
        rows.append({
            "scene": scene_name,
            "same_first_stage_node": bool(ref.tree.best_first_stage == low.tree.best_first_stage),
            "same_kept_nodes": same_tree,
            "same_plan_branch": bool(same_tree and ref.tree.best_child == low.tree.best_child),
            "max_plan_diff_m": float(np.max(np.abs(ref.plan[:, :2] - low.plan[:, :2]))),
            "max_stage1_prediction_diff_m": float(first_pred.max()) if first_pred.size else 0.0,
            "max_stage2_prediction_diff_m": float(second_pred.max()) if second_pred.size else None,
            "max_stage1_score_diff": float(score_diff.max()) if score_diff.size else 0.0,
        })
    return {"config": name, "scenes": rows,
            "plan_changed": sum(not r["same_plan_branch"] for r in rows), "count": len(rows)}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--configs", default="reference,cpu")
    parser.add_argument("--dtypes", default="float32,bfloat16")
    parser.add_argument("--batches", default="16,64")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--xla", default="individual_dot,default",
                        help="comma list of train.xla_options.COMPILER_OPTIONS presets")
    parser.add_argument("--rounds", type=int, default=5,
                        help="interleaved rounds of the batch-1 plan() over all variants")
    parser.add_argument("--agreement", action="store_true",
                        help="also compare bf16 with f32 plans on a few scenes")
    parser.add_argument("--out")
    args = parser.parse_args(argv)
    result = result_header()
    calls = {}
    for name, dtype, xla, cfg in config_sweep(args.configs, args.dtypes, args.xla):
        params = model.init_params(jax.random.PRNGKey(0), cfg)
        scene = bench_scene(cfg)
        run = {"config": name, "compute_dtype": dtype,
               "resolved_compute_dtype": cfg.model.compute_dtype,
               "kernels": cfg.model.kernels, "xla": xla,
               "params": model.count_params(params),
               "latency_batch1": stage_timings(cfg, params, scene, args.repeats, xla, calls,
                                               f"{name}/{dtype}/{xla}"),
               "throughput": [throughput(cfg, params, scene, int(b),
                                         max(args.repeats // 2, 3), xla)
                              for b in args.batches.split(",") if b]}
        result["runs"].append(run)
        print(f"{name}/{dtype}/{xla}: total "
              f"{run['latency_batch1']['total']['median_ms']:.1f} ms", flush=True)
    if args.rounds > 0:
        result["interleaved_total_batch1"] = interleaved(calls, rounds=args.rounds,
                                                         repeats=args.repeats)
        print_interleaved(result["interleaved_total_batch1"], decimals=1)
    if args.agreement:
        result["bf16_agreement"] = [dtype_agreement(name, xla=args.xla.split(",")[0])
                                    for name in args.configs.split(",")]
    emit(result, args.out)


if __name__ == "__main__":
    use_tcmalloc()
    main()

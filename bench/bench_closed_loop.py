"""Closed-loop benchmark: scene-steps per second of each planner at several batch sizes, and
the wall time of 100 scenes x 15 s.

    python -m bench.bench_closed_loop [--data ../shared/data/scenarionet]
        [--planners log_replay,constant_velocity,idm,pdm_closed,dtpp] [--batches 1,8]
        [--scenes 100] [--steps 150] [--reactive] [--checkpoint DIR] [--config cpu]
        [--xla individual_dot] [--out FILE]

The scenes are the data folder's scenarios whose log allows `--steps` steps after t0 (15 s
by default), cycled to `--scenes` scenes. For each planner and batch size B, one batch is run
twice through jax.jit(jax.vmap(simulate)) (train.closed_loop.simulate_planner): the first call
includes compilation, the second gives the warm rate (B * steps / seconds). The 100-scene
time is measured directly (all scenes, largest batch) for the planners listed in
`--full-run` and extrapolated from the warm rate for the others (both reported, marked).
DTPP uses `--checkpoint` when given, else untrained weights (same cost per step). Prints JSON.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import configs
from bench.common import emit, machine
from train import cli_common, closed_loop
from train.allocator import use_tcmalloc
from train.xla_options import EVALUATION_PRESET, add_xla_argument

SHARED = Path(__file__).resolve().parents[2] / "shared"


def full_length_worlds(data: str, cfg, steps: int, count: int):
    """`count` ego-test entries (train.closed_loop.Entry) of `steps` steps, cycled."""
    worlds, _ = closed_loop.load_worlds(data, cfg=cfg, num_steps=steps)
    full = [w for w in worlds if w.steps == steps]
    if not full:
        raise SystemExit(f"{data}: no scenario with {steps} steps after t0")
    return [full[i % len(full)] for i in range(count)], len(full)


def planner_rates(name, cfg, params, worlds, batches, reactive: bool,
                  xla: str = EVALUATION_PRESET) -> list[dict]:
    """Cold and warm scene-steps/s of one planner at each batch size."""
    rows = []
    for batch in batches:
        two = worlds[:batch] * 2  # two batches of equal length: compile + warm
        _, timing, _ = closed_loop.simulate_planner(name, cfg, params, two, reactive=reactive,
                                                    batch_size=batch, xla=xla)
        rows.append({"batch": batch, "first_call_seconds": timing["first_call_seconds"],
                     "warm_scene_steps_per_second": timing["warm_scene_steps_per_second"]})
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", default=str(SHARED / "data" / "scenarionet"))
    parser.add_argument("--planners", default="log_replay,constant_velocity,idm,pdm_closed,dtpp")
    parser.add_argument("--batches", default="1,8")
    parser.add_argument("--scenes", type=int, default=100)
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--full-run", default="log_replay,constant_velocity,idm",
                        help="planners whose 100-scene time is measured, not extrapolated")
    parser.add_argument("--reactive", action="store_true")
    parser.add_argument("--checkpoint")
    parser.add_argument("--config", default="cpu")
    add_xla_argument(parser, "the simulation")
    parser.add_argument("--out")
    args = parser.parse_args(argv)
    cfg = configs.load(args.config)
    planners = args.planners.split(",")
    batches = [int(b) for b in args.batches.split(",")]
    worlds, distinct = full_length_worlds(args.data, cfg, args.steps, args.scenes)
    params, origin, cfg = cli_common.planner_params(cfg, args.checkpoint, planners)
    result = {"machine": machine(), "data": args.data, "distinct_scenes": distinct,
              "scenes": args.scenes, "steps": args.steps, "reactive": args.reactive,
              "xla": args.xla, "params": origin, "planners": {}}
    for name in planners:
        rates = planner_rates(name, cfg, params, worlds, batches, args.reactive, args.xla)
        best = max(rates, key=lambda r: r["warm_scene_steps_per_second"] or 0.0)
        entry = {"rates": rates, "best_batch": best["batch"]}
        total_steps = args.scenes * args.steps
        entry["extrapolated_seconds_for_all_scenes"] = \
            total_steps / best["warm_scene_steps_per_second"]
        if name in args.full_run.split(","):
            start = time.perf_counter()
            closed_loop.simulate_planner(name, cfg, params, worlds, reactive=args.reactive,
                                         batch_size=best["batch"])
            entry["measured_seconds_for_all_scenes"] = time.perf_counter() - start
        result["planners"][name] = entry
        print(f"{name}: " + ", ".join(
            f"batch {r['batch']} {r['warm_scene_steps_per_second']:.1f} scene-steps/s"
            for r in rates), flush=True)
    emit(result, args.out)


if __name__ == "__main__":
    use_tcmalloc()
    main()

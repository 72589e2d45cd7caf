"""Evaluate planners open loop (and closed loop) with nuPlan's metrics.

    python -m train.evaluate --mode open_loop --planner dtpp --checkpoint runs/cpu \
        --data data/sumo --out runs/eval [--split val] [--batch 16]

Writes per-scene and aggregate JSON, a markdown table and plots to --out. A scene that
fails is reported, not fatal.
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import time
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from dtpp_jax.config import Config
from dtpp_jax.data import shards
from dtpp_jax.eval import open_loop_eval
from dtpp_jax.eval.planners import PLANNERS, make_planner
from train.allocator import use_tcmalloc
from train.cli_common import (add_config_arguments, add_ego_arguments,
                              config_from_args, planner_params)
from train.closed_loop import closed_loop_report
from train.xla_options import EVALUATION_PRESET, add_xla_argument, compiler_options

def open_loop_metrics(planner: str, cfg: Config, params, dataset, *, batch_size: int,
                      max_batches: int = 0, xla: str = EVALUATION_PRESET) -> dict:
    """Aggregate and per-scene open-loop metrics of one planner on a ShardDataset (jitted
    with the train.xla_options compiler-option preset `xla`)."""
    fn = jax.jit(functools.partial(open_loop_eval.sample_metrics, make_planner(planner, cfg=cfg)),
                 compiler_options=compiler_options(xla))
    num = len(dataset)
    batch_size = min(batch_size, num)
    order = np.arange(num)
    per_sample: dict[str, list] = {}
    started = time.perf_counter()
    stops = range(0, num - num % batch_size, batch_size)
    for b, start in enumerate(tqdm(stops, desc=f"open loop {planner}", unit="batch")):
        if max_batches and b >= max_batches:
            break
        batch = shards.take(dataset, order[start:start + batch_size])
        out = jax.device_get(fn(params, batch, jax.random.PRNGKey(b)))
        for k, v in out.items():
            per_sample.setdefault(k, []).append(np.asarray(v))
    seconds = time.perf_counter() - started
    arrays = {k: np.concatenate(v) for k, v in per_sample.items()}
    used = len(arrays["plan"])
    truth = shards.take(dataset, order[:used]).truth
    scene_ids = dataset.scene_ids[:used]
    score_fn = jax.jit(functools.partial(open_loop_eval.scene_score, cfg=cfg.open_loop),
                       compiler_options=compiler_options(xla))
    scores = open_loop_eval.scene_scores(score_fn, arrays["plan"], np.asarray(truth.ego_future),
                                         np.asarray(truth.ego_future_valid), scene_ids)
    summary = {"planner": planner, "samples": used, "scenes": len(scores),
               "open_loop_score": float(np.mean(list(scores.values()))) if scores else 0.0,
               "samples_per_second": used / max(seconds, 1e-9)}
    for name in [k for k in arrays if k.startswith("plan_") and not k.endswith("_count")
                 and k != "plan_valid"]:
        counts = arrays[f"{name}_count"]
        summary[name] = float((arrays[name] * counts).sum() / max(counts.sum(), 1))
    summary["plan_valid_fraction"] = float(arrays["plan_valid"].mean())
    return {"summary": summary, "per_scene": scores}


def markdown_table(rows: list[dict], columns: list[str]) -> str:
    head = "| " + " | ".join(columns) + " |\n|" + "---|" * len(columns) + "\n"
    body = "".join("| " + " | ".join(_fmt(r.get(c, "")) for c in columns) + " |\n" for r in rows)
    return head + body


def _fmt(value) -> str:
    return f"{value:.3f}" if isinstance(value, float) else str(value)


def tree_figures(cfg: Config, params, dataset, out_png: Path, count: int = 4,
                 xla: str = EVALUATION_PRESET) -> None:
    """Plot DTPP's planned trees with predicted scenario trees for a few samples."""
    from dtpp_jax.eval.plots import save_tree_figure
    from dtpp_jax.planner.plan import plan
    from dtpp_jax.scene import index

    planner = jax.jit(functools.partial(plan, cfg=cfg), compiler_options=compiler_options(xla))
    picks = np.linspace(0, len(dataset) - 1, count).astype(int)
    items = []
    for i in picks:
        sample = index(dataset.samples, int(i))
        out = jax.device_get(planner(params, sample.scene))
        items.append((sample.scene, out, sample.truth, f"{dataset.scene_ids[i]} #{i}"))
    save_tree_figure(out_png, items)


def open_loop_report(cfg: Config, checkpoint_dir: str | None, data_dir: str, out_dir: Path, *,
                     planners=("dtpp", "constant_velocity"), split: str = "val",
                     batch_size: int = 16, xla: str = EVALUATION_PRESET) -> dict:
    """Open-loop evaluation of several planners; writes JSON, report.md and trees.png.
    xla: the train.xla_options compiler-option preset of the planners' jit."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    params, origin, cfg = planner_params(cfg, checkpoint_dir, planners)
    dataset = shards.load_split(data_dir, split, scene_cfg=cfg.scene)
    results = {}
    for name in planners:
        results[name] = open_loop_metrics(name, cfg, params, dataset, batch_size=batch_size,
                                          xla=xla)
    (out_dir / "open_loop.json").write_text(json.dumps(results, indent=2, default=float))
    columns = ["planner", "scenes", "samples", "open_loop_score", "plan_ade_3s", "plan_fde_3s",
               "plan_ade_8s", "plan_fde_8s", "plan_ahe_8s"]
    table = markdown_table([r["summary"] for r in results.values()], columns)
    lines = [f"# dtpp-jax evaluation ({split} split of {data_dir})", "",
             "Open loop (ego follows the log; errors in m / rad; score: nuPlan OLS in [0, 1]).",
             f"DTPP parameters: {origin}.", "", table]
    if params is not None:
        tree_figures(cfg, params, dataset, out_dir / "trees.png", xla=xla)
        lines += ["", "![planned trees](trees.png)"]
    curves = Path(checkpoint_dir or "") / "curves.png"
    if checkpoint_dir and curves.exists():
        link = os.path.relpath(curves.resolve(), out_dir.resolve())  # the report moves with it
        lines += ["", f"![training curves]({link})"]
    (out_dir / "report.md").write_text("\n".join(lines) + "\n")
    print(table)
    return results


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mode", default="open_loop",
                        choices=("open_loop", "closed_loop_nonreactive", "closed_loop_reactive"))
    parser.add_argument("--planner", default="dtpp", help=f"comma-separated, of {PLANNERS}")
    parser.add_argument("--checkpoint", help="training workdir (for DTPP planners)")
    add_config_arguments(parser)
    parser.add_argument("--data", required=True)
    parser.add_argument("--split", default="val")
    parser.add_argument("--out", required=True)
    parser.add_argument("--batch", type=int, default=16)
    add_xla_argument(parser, "the planners")
    add_ego_arguments(parser)
    args = parser.parse_args(argv)
    cfg = config_from_args(args)
    planners = tuple(args.planner.split(","))
    if args.mode == "open_loop":
        open_loop_report(cfg, args.checkpoint, args.data, Path(args.out), planners=planners,
                         split=args.split, batch_size=args.batch, xla=args.xla)
    else:
        closed_loop_report(cfg, args.checkpoint, args.data, Path(args.out), planners=planners,
                           reactive=args.mode == "closed_loop_reactive",
                           batch_size=args.batch, ego=args.ego, max_egos=args.max_egos,
                           tests=args.tests,
                           xla=args.xla)


if __name__ == "__main__":
    use_tcmalloc()
    main()

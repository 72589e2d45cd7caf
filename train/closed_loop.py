"""Closed-loop evaluation (nuPlan-style CL-NR / CL-R) of planners on ScenarioNet scenarios.

    python -m train.closed_loop --data ../shared/data/scenarionet --out runs/cl \
        --planner log_replay,constant_velocity,idm,pdm_closed [--reactive] [--batch 8] \
        [--max-scenes 20] [--steps 150] [--checkpoint runs/cpu]

(also reached through `python -m train.evaluate --mode closed_loop_nonreactive|_reactive`).
Every `*.pkl` under the data folder (recursively, sorted) with a recorded ego (sdc_id) and at
least MIN_FUTURE_STEPS logged steps after t0 becomes a SimScenario at t0 = the first step with
a full 2 s history (H - 1); it runs min(num_steps, logged steps after t0) steps (15 s where the
log allows). A scene that fails is reported (file, reason) and skipped. Scenes of equal length
are batched (the last batch padded by repeating a scene, masked out of the results) and run
through jax.jit(jax.vmap(simulate)) per planner. Writes closed_loop.json (per scene and
aggregate), closed_loop.md (table) and rollouts.png to --out.
"""
from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from dtpp_jax.config import Config
from dtpp_jax.data import scenarionet as sn
from dtpp_jax.eval.planners import PLANNERS, make_planner
from dtpp_jax.sim import agent_paths, rollout, world as world_lib
from dtpp_jax.sim.metrics import METRICS
from dtpp_jax.sim.sim_config import SimConfig
from train.allocator import use_tcmalloc
from train.xla_options import EVALUATION_PRESET, add_xla_argument, compiler_options

NEEDS_PARAMS = ("dtpp", "dtpp_no_prune", "tpp")
MIN_FUTURE_STEPS = 30  # 3 s of log after t0, at least
FIGURE_SCENES = 3


def load_worlds(data_dir: str | Path, *, cfg: Config, num_steps: int, max_scenes: int = 0,
                world_cfg: world_lib.WorldConfig = world_lib.WorldConfig(), files=None):
    """([(file, SimScenario, steps)], [(file, reason)]) for the scenarios under data_dir
    (or exactly `files`, a list of .pkl paths, when given)."""
    folder = Path(data_dir)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: not a directory of ScenarioNet .pkl files")
    t0 = cfg.scene.history_steps - 1
    worlds, failures = [], []
    for file in sorted(folder.rglob("*.pkl")) if files is None else [Path(f) for f in files]:
        if max_scenes and len(worlds) >= max_scenes:
            break
        try:
            prep = sn.prepare_scenario(sn.load_scenario(file), source=str(file))
            if prep.sdc_id is None:
                raise ValueError("no recorded ego (metadata sdc_id)")
            available = prep.steps - 1 - t0
            if available < MIN_FUTURE_STEPS:
                raise ValueError(f"log of {prep.steps} steps: {available} after t0={t0}, "
                                 f"need >= {MIN_FUTURE_STEPS}")
            steps = min(num_steps, available)
            world = world_lib.sim_scenario_from_scenarionet(
                prep, num_steps=steps, t0=t0, cfg=world_cfg, scene_cfg=cfg.scene,
                planner_cfg=cfg.planner, source=str(file))
        except (ValueError, KeyError, TypeError, IndexError) as err:
            failures.append((str(file), f"{type(err).__name__}: {err}"))
            continue
        worlds.append((str(file), world, steps))
    return worlds, failures


def batches(worlds, batch_size: int):
    """Yield (steps, [indices], count) with equal step counts; short batches are padded by
    repeating their first scene (count = real scenes)."""
    by_steps: dict[int, list[int]] = {}
    for i, (_, _, steps) in enumerate(worlds):
        by_steps.setdefault(steps, []).append(i)
    for steps, members in sorted(by_steps.items()):
        for start in range(0, len(members), batch_size):
            chunk = members[start:start + batch_size]
            yield steps, chunk + [chunk[0]] * (batch_size - len(chunk)), len(chunk)


def simulate_planner(name: str, cfg: Config, params, worlds, *, reactive: bool,
                     batch_size: int, sim_cfg: SimConfig = SimConfig(), seed: int = 0,
                     lane_half_width: float = rollout.LANE_HALF_WIDTH_M,
                     xla: str = EVALUATION_PRESET):
    """Run one planner on every world (compiled with the train.xla_options preset `xla`).
    Returns (per-scene dicts, timing dict, outputs by world index (numpy ClosedLoopOutput))."""
    planner = make_planner(name, cfg=cfg)
    compiled: dict[int, callable] = {}
    agents = [agent_paths.reactive_agents(w) for _, w, _ in worlds] if reactive else None
    records, outputs = {}, {}
    cold = warm = 0.0
    warm_steps = total_steps = 0
    plan = list(batches(worlds, min(batch_size, max(len(worlds), 1))))
    for b, (steps, members, count) in enumerate(tqdm(plan, desc=f"closed loop {name}",
                                                     unit="batch")):
        if steps not in compiled:
            compiled[steps] = jax.jit(jax.vmap(functools.partial(
                rollout.simulate, planner, num_steps=steps, reactive=reactive,
                scene_cfg=cfg.scene, planner_cfg=cfg.planner, sim_cfg=sim_cfg,
                lane_half_width=lane_half_width),
                in_axes=(None, 0, 0)), compiler_options=compiler_options(xla))
            first = True
        else:
            first = False
        stacked = world_lib.stack_scenarios([worlds[i][1] for i in members])
        keys = jax.random.split(jax.random.PRNGKey(seed + b), len(members))
        extra = {"agents": agent_paths.stack_reactive_agents([agents[i] for i in members])} \
            if reactive else {}
        began = time.perf_counter()
        out = jax.device_get(compiled[steps](params, stacked, keys, **extra))
        seconds = time.perf_counter() - began
        total_steps += count * steps
        if first:
            cold += seconds
        else:
            warm += seconds
            warm_steps += count * steps
        for slot, i in enumerate(members[:count]):
            one = jax.tree_util.tree_map(lambda x: np.asarray(x)[slot], out)
            outputs[i] = one
            records[i] = scene_record(worlds[i][0], worlds[i][2], one)
    timing = {"total_seconds": cold + warm, "first_call_seconds": cold,
              "scene_steps": total_steps,
              "scene_steps_per_second": total_steps / max(cold + warm, 1e-9),
              "warm_scene_steps_per_second": warm_steps / warm if warm_steps else None,
              "batch_size": batch_size, "xla": xla}
    return [records[i] for i in sorted(records)], timing, outputs


def scene_record(file: str, steps: int, out: rollout.ClosedLoopOutput) -> dict:
    """JSON-ready result of one scene."""
    deviation = np.linalg.norm(out.ego[:, :2] - out.expert[:, :2], axis=-1)
    return {"file": file, "steps": steps, "score": float(out.score),
            "metrics": {k: float(v.value) if bool(v.valid) else None
                        for k, v in out.metrics.items()},
            "fallback_steps": int(out.fallback_steps),
            "idm_agents_active": int(out.idm_agents_active),
            "max_deviation_from_log_m": float(deviation.max())}


def aggregate(records: list[dict], *, reactive: bool) -> dict:
    """Mean score (CL-NR or CL-R) and each metric's mean over the scenes where it is valid."""
    out = {"scenes": len(records),
           "CL-R" if reactive else "CL-NR": float(np.mean([r["score"] for r in records]))
           if records else None}
    for name in METRICS:
        values = [r["metrics"][name] for r in records if r["metrics"][name] is not None]
        out[name] = float(np.mean(values)) if values else None
    out["fallback_steps"] = int(sum(r["fallback_steps"] for r in records))
    return out


def planner_params(cfg: Config, checkpoint_dir: str | None, planners) -> tuple[object, str]:
    """(params, origin) for the DTPP planners: the checkpoint, else untrained init."""
    if not any(p in NEEDS_PARAMS for p in planners):
        return None, "none"
    if checkpoint_dir:
        from train.evaluate import load_params

        params, _ = load_params(checkpoint_dir, cfg)
        return params, f"checkpoint {checkpoint_dir}"
    from dtpp_jax import model

    return model.init_params(jax.random.PRNGKey(cfg.seed), cfg), "UNTRAINED (model.init_params)"


def closed_loop_report(cfg: Config, checkpoint_dir: str | None, data_dir: str, out_dir: Path, *,
                       planners=("log_replay", "constant_velocity"), reactive: bool = False,
                       batch_size: int = 8, max_scenes: int = 0, num_steps: int = 150,
                       lane_half_width: float = rollout.LANE_HALF_WIDTH_M, files=None,
                       xla: str = EVALUATION_PRESET) -> dict:
    """Closed-loop evaluation of several planners (module docstring); returns the JSON dict.

    files: evaluate exactly these .pkl files (e.g. a held-out split) instead of data_dir's.
    lane_half_width: m, the metrics' lane half width where the map gives none (sim.rollout).
    xla: the train.xla_options compiler-option preset of the simulation's jit.
    """
    unknown = [p for p in planners if p not in PLANNERS]
    if unknown:
        raise ValueError(f"unknown planner(s) {unknown}; expected some of {PLANNERS}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    worlds, failures = load_worlds(data_dir, cfg=cfg, num_steps=num_steps, max_scenes=max_scenes,
                                   files=files)
    for file, reason in failures:
        print(f"skipped {file}: {reason}")
    if not worlds:
        raise ValueError(f"{data_dir}: no usable scenario ({len(failures)} skipped)")
    params, origin = planner_params(cfg, checkpoint_dir, planners)
    mode = "CL-R" if reactive else "CL-NR"
    report = {"mode": mode, "data": str(data_dir), "params": origin,
              "fallback_lane_half_width_m": lane_half_width,
              "skipped": [{"file": f, "reason": r} for f, r in failures], "planners": {}}
    figures = []
    for name in planners:
        records, timing, outputs = simulate_planner(name, cfg, params, worlds,
                                                    reactive=reactive, batch_size=batch_size,
                                                    lane_half_width=lane_half_width, xla=xla)
        report["planners"][name] = {"summary": {**aggregate(records, reactive=reactive),
                                                **timing}, "per_scene": records}
        figures += [_figure_item(worlds[i], outputs[i], name) for i in
                    range(min(FIGURE_SCENES, len(worlds)))]
    (out_dir / "closed_loop.json").write_text(json.dumps(report, indent=2))
    table = _table(report, mode)
    (out_dir / "closed_loop.md").write_text(
        f"# Closed loop ({mode}) on {data_dir}\n\n{len(worlds)} scenes, {len(failures)} "
        f"skipped; DTPP params: {origin}; drivable area: lane strips of the map's widths "
        f"({lane_half_width} m half width where it has none) and road corridors.\n\n{table}"
        "\n![rollouts](rollouts.png)\n")
    from dtpp_jax.eval.plots import save_rollout_figure

    save_rollout_figure(out_dir / "rollouts.png", figures, columns=FIGURE_SCENES)
    print(table)
    return report


def _figure_item(entry, out: rollout.ClosedLoopOutput, planner: str) -> dict:
    file, world, _ = entry
    return {"ego": out.ego, "expert": out.expert, "objects": out.objects,
            "objects_valid": out.objects_valid, "lanes": np.asarray(world.lanes),
            "lanes_valid": np.asarray(world.lanes_valid),
            "title": f"{planner}: {Path(file).stem[:28]} score {float(out.score):.2f}"}


def _table(report: dict, mode: str) -> str:
    columns = ["planner", "scenes", mode, *METRICS, "scene_steps_per_second", "total_seconds"]
    short = {name: name.replace("ego_", "").replace("_compliance", "")[:18] for name in METRICS}
    head = "| " + " | ".join(short.get(c, c) for c in columns) + " |\n" + \
        "|" + "---|" * len(columns) + "\n"
    rows = []
    for name, result in report["planners"].items():
        summary = {"planner": name, **result["summary"]}
        rows.append("| " + " | ".join(_fmt(summary.get(c)) for c in columns) + " |")
    return head + "\n".join(rows) + "\n"


def _fmt(value) -> str:
    if value is None:
        return "-"
    return f"{value:.3f}" if isinstance(value, float) else str(value)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--planner", default="log_replay,constant_velocity",
                        help=f"comma-separated, of {PLANNERS}")
    parser.add_argument("--reactive", action="store_true")
    parser.add_argument("--checkpoint")
    parser.add_argument("--config", default="cpu", help="used when no checkpoint is given")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--max-scenes", type=int, default=0)
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--lane-half-width", type=float, default=rollout.LANE_HALF_WIDTH_M,
                        help="m, the lane half width where the map gives none")
    add_xla_argument(parser, "the simulation")
    args = parser.parse_args(argv)
    import configs

    closed_loop_report(configs.load(args.config), args.checkpoint, args.data, Path(args.out),
                       planners=tuple(args.planner.split(",")), reactive=args.reactive,
                       batch_size=args.batch, max_scenes=args.max_scenes, num_steps=args.steps,
                       lane_half_width=args.lane_half_width, xla=args.xla)


if __name__ == "__main__":
    use_tcmalloc()
    main()

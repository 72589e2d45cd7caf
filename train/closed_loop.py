"""Closed-loop evaluation (nuPlan-style CL-NR / CL-R) of planners on ego-tests of recorded
scenarios.

    python -m train.closed_loop --data ../shared/data/scenarionet --out runs/cl \
        --planner log_replay,constant_velocity,idm,pdm_closed [--reactive] [--batch 8] \
        [--ego vehicles --max-egos 8] [--max-scenes 20] [--steps 150] [--checkpoint runs/cpu]

(also reached through `python -m train.evaluate --mode closed_loop_nonreactive|_reactive`).
Inputs: every ScenarioNet `*.pkl` under --data (recursively, sorted), plus the CommonRoad XML
files and Argoverse 2 scenarios that those readers find there (when their modules exist).
Each scenario gives its ego-tests (dtpp_jax.eval.ego_tests): `--ego sdc` the recorded
self-driving car only, `--ego vehicles` every eligible recorded vehicle (the SDC first, at
most --max-egos per scenario). A test runs `steps` steps from its own t0 (15 s where the log
allows, rounded to ego_tests.STEP_BUCKETS). A scenario or test that fails is reported (file,
reason) and skipped. Tests of equal length are batched (the last batch padded by repeating a
test, masked out of the results), the batch sharded over the available devices, and run
through jax.jit(jax.vmap(simulate)) per planner.

Writes closed_loop.json (per test, per planner: mean with its 95 % bootstrap interval, per
scenario type and per metric; paired differences between planners), closed_loop.md (tables
with the intervals; a paired difference whose interval contains 0 is a tie) and rollouts.png
(the worst tests of each planner).
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import time
from pathlib import Path

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm import tqdm

from dtpp_jax.config import Config
from dtpp_jax.data import scenarionet as sn
from dtpp_jax.eval import ego_tests, statistics
from dtpp_jax.eval.planners import PLANNERS, make_planner, tpp_cost_weights
from dtpp_jax.planner.plan import plan as dtpp_plan
from dtpp_jax.sim import agent_paths, rollout, world as world_lib, world_builder
from dtpp_jax.sim.metrics import METRICS
from train.allocator import use_tcmalloc
from train.cli_common import (EGO_MODES, add_config_arguments, add_ego_arguments,
                              config_from_args, planner_params)
from train.xla_options import (EVALUATION_PRESET, add_xla_argument, compiler_options,
                               set_cpu_devices)

FIGURE_TESTS = 3  # worst tests plotted per planner
FAILURE_TESTS = 2  # of them, failing tests drawn with the decision at the failing step
TREE_PLANNERS = ("dtpp", "dtpp_no_prune", "tpp")


@dataclasses.dataclass(frozen=True)
class Entry:
    """One ego-test ready to simulate: the test, its world and its scenario-type tags."""

    test: ego_tests.EgoTest
    world: world_lib.SimScenario
    tags: tuple[str, ...]
    source: str = "unknown"  # the recording's data set (metadata 'dataset'), e.g. waymo, highd

    @property
    def steps(self) -> int:
        return self.test.steps

    @property
    def kind(self) -> str:
        return ego_tests.primary_type(self.tags)


def scenario_inputs(data_dir: str | Path) -> list[Path]:
    """Loadable scenario inputs under data_dir, sorted: ScenarioNet pickles, then the
    CommonRoad XML files and Argoverse 2 scenario folders that those readers find."""
    folder = Path(data_dir)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: not a directory of scenario files")
    inputs = sorted(folder.rglob("*.pkl"))
    for reader in _other_readers():
        inputs += reader.find_inputs(folder)
    return inputs


def _other_readers() -> list:
    from dtpp_jax.data import argoverse2, commonroad

    return [commonroad, argoverse2]


def dataset_of(scenario: dict) -> str:
    """The data set a ScenarioNet dict comes from (metadata 'dataset'; 'unknown' when absent)."""
    return str(scenario.get("metadata", {}).get("dataset") or "unknown")


def load_scenario_any(path: str | Path) -> dict:
    """The ScenarioNet dict of one input: a pickle, a CommonRoad .xml file or an Argoverse 2
    scenario folder."""
    path = Path(path)
    if path.suffix == ".pkl":
        return sn.load_scenario(path)
    commonroad, argoverse2 = _other_readers()
    return (commonroad if path.suffix == ".xml" else argoverse2).load_scenario(path)


def load_worlds(data_dir: str | Path, *, cfg: Config, num_steps: int, max_scenes: int = 0,
                ego: str = "sdc", max_egos: int = 8, files=None
                ) -> tuple[list[Entry], list[tuple[str, str]]]:
    """([Entry], [(input, reason)]) for the ego-tests of the scenarios under data_dir (or
    exactly `files`, a list of inputs, when given). max_scenes caps the scenarios read (0 =
    all); ego / max_egos select the tests (module docstring); num_steps caps their length."""
    if ego not in EGO_MODES:
        raise ValueError(f"--ego {ego!r}: expected one of {EGO_MODES}")
    inputs = scenario_inputs(data_dir) if files is None else [Path(f) for f in files]
    entries, failures, scenes = [], [], 0
    for file in inputs:
        if max_scenes and scenes >= max_scenes:
            break
        try:
            raw = load_scenario_any(file)
            prep = sn.prepare_scenario(raw, source=str(file))
        except (ValueError, KeyError, TypeError, IndexError, OSError, ImportError) as err:
            failures.append((str(file), f"{type(err).__name__}: {err}"))
            continue
        tests, reason = ego_tests.select_egos(
            prep, file=str(file), mode=ego, max_per_scene=max_egos,
            history_steps=cfg.scene.history_steps, max_steps=num_steps,
            min_steps=min(ego_tests.MIN_STEPS, num_steps))
        if not tests:
            failures.append((str(file), reason))
            continue
        scenes += 1
        for test in tests:
            try:
                entries.append(_entry(prep, test, cfg, dataset_of(raw)))
            except (ValueError, KeyError, TypeError, IndexError) as err:
                failures.append((f"{file} (ego {test.ego_id})", f"{type(err).__name__}: {err}"))
    return entries, failures


def load_listed(list_file: str | Path, data_dir: str | Path, *, cfg: Config
                ) -> tuple[list[Entry], list[tuple[str, str]]]:
    """([Entry], [(input, reason)]) for exactly the ego-tests of a benchmark list
    (train.benchmark; inputs relative to data_dir), in the list's order."""
    listing = json.loads(Path(list_file).read_text())
    if not isinstance(listing, dict) or not isinstance(listing.get("tests"), list):
        raise ValueError(f"{list_file}: not a benchmark list (expected a JSON object with "
                         "a 'tests' list; make one with `python -m train.benchmark`)")
    by_input: dict[str, list[dict]] = {}
    for item in listing["tests"]:
        by_input.setdefault(item["input"], []).append(item)
    entries, failures = [], []
    for name, items in by_input.items():
        file = Path(data_dir) / name
        try:
            raw = load_scenario_any(file)
            prep = sn.prepare_scenario(raw, source=str(file))
            for item in items:
                test = ego_tests.EgoTest(file=str(file), scenario_id=item["scenario_id"],
                                         ego_id=item["ego_id"], is_sdc=item["is_sdc"],
                                         t0=int(item["t0"]), steps=int(item["steps"]))
                entries.append(_entry(prep, test, cfg, dataset_of(raw)))
        except (ValueError, KeyError, TypeError, IndexError, OSError, ImportError) as err:
            failures.append((str(file), f"{type(err).__name__}: {err}"))
    return entries, failures


def _entry(prep, test: ego_tests.EgoTest, cfg: Config, source: str) -> Entry:
    world = world_builder.sim_scenario_from_scenarionet(
        prep, num_steps=test.steps, t0=test.t0, ego_id=test.ego_id, cfg=cfg.world,
        scene_cfg=cfg.scene, planner_cfg=cfg.planner, source=test.file)
    if not np.asarray(world.lane_on_route).any():
        raise ValueError("no lane along the ego's recorded future (off the mapped roads)")
    return Entry(test, world, ego_tests.scenario_tags(world, test.steps,
                                                      scenario_id=test.scenario_id), source)


def batches(entries, batch_size: int):
    """Yield (steps, [indices], count) with equal step counts; short batches are padded by
    repeating their first test (count = real tests)."""
    by_steps: dict[int, list[int]] = {}
    for i, entry in enumerate(entries):
        by_steps.setdefault(entry.steps, []).append(i)
    for steps, members in sorted(by_steps.items()):
        for start in range(0, len(members), batch_size):
            chunk = members[start:start + batch_size]
            yield steps, chunk + [chunk[0]] * (batch_size - len(chunk)), len(chunk)


def test_sharding() -> NamedSharding:
    """Shards a leading test axis over every available device (a 1-D mesh "tests")."""
    return NamedSharding(Mesh(np.array(jax.devices()), ("tests",)), PartitionSpec("tests"))


def device_batch_size(batch_size: int, num_devices: int) -> int:
    """batch_size rounded up to a multiple of num_devices (each device gets equal tests)."""
    return -(-max(batch_size, 1) // num_devices) * num_devices


def simulate_planner(name: str, cfg: Config, params, entries, *, reactive: bool,
                     batch_size: int, seed: int = 0,
                     lane_half_width: float = rollout.LANE_HALF_WIDTH_M,
                     xla: str = EVALUATION_PRESET):
    """Run one planner on every ego-test (compiled with the train.xla_options preset `xla`,
    tests sharded over jax.devices()). Returns (per-test dicts, timing dict, numpy
    ClosedLoopOutput by entry index)."""
    planner = make_planner(name, cfg=cfg)
    sharding = test_sharding()
    batch_size = device_batch_size(min(batch_size, max(len(entries), 1)),
                                   sharding.mesh.devices.size)
    compiled: dict[int, callable] = {}
    agents = [agent_paths.reactive_agents(e.world) for e in entries] if reactive else None
    records, outputs = {}, {}
    cold = warm = 0.0
    warm_steps = total_steps = 0
    plan = list(batches(entries, batch_size))
    for b, (steps, members, count) in enumerate(tqdm(plan, desc=f"closed loop {name}",
                                                     unit="batch")):
        first = steps not in compiled
        if first:
            compiled[steps] = jax.jit(jax.vmap(functools.partial(
                rollout.simulate, planner, num_steps=steps, reactive=reactive,
                scene_cfg=cfg.scene, planner_cfg=cfg.planner, sim_cfg=cfg.sim,
                lane_half_width=lane_half_width),
                in_axes=(None, 0, 0)), compiler_options=compiler_options(xla))
        stacked = world_lib.stack_scenarios([entries[i].world for i in members])
        keys = jax.random.split(jax.random.PRNGKey(seed + b), len(members))
        extra = {"agents": agent_paths.stack_reactive_agents([agents[i] for i in members])} \
            if reactive else {}
        stacked, keys, extra = jax.device_put((stacked, keys, extra), sharding)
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
            records[i] = test_record(entries[i], one)
    timing = {"total_seconds": cold + warm, "first_call_seconds": cold,
              "scene_steps": total_steps,
              "scene_steps_per_second": total_steps / max(cold + warm, 1e-9),
              "warm_scene_steps_per_second": warm_steps / warm if warm_steps else None,
              "batch_size": batch_size, "devices": int(sharding.mesh.devices.size), "xla": xla}
    return [records[i] for i in sorted(records)], timing, outputs


def test_record(entry: Entry, out: rollout.ClosedLoopOutput) -> dict:
    """JSON-ready result of one ego-test."""
    deviation = np.linalg.norm(out.ego[:, :2] - out.expert[:, :2], axis=-1)
    return {**entry.test.as_dict(), "type": entry.kind, "tags": list(entry.tags),
            "source": entry.source,
            "score": float(out.score),
            "metrics": {k: float(v.value) if bool(v.valid) else None
                        for k, v in out.metrics.items()},
            "fallback_steps": int(out.fallback_steps),
            "idm_agents_active": int(out.idm_agents_active),
            "max_deviation_from_log_m": float(deviation.max())}


def aggregate(records: list[dict], *, reactive: bool) -> dict:
    """Mean score (CL-NR or CL-R) with its 95 % bootstrap interval, the same per scenario type
    and per source data set, and each metric's mean over the tests where it is valid."""
    mode = "CL-R" if reactive else "CL-NR"
    scores = {r["test_id"]: r["score"] for r in records}
    overall = statistics.bootstrap_mean(list(scores.values()))
    out = {"tests": len(records), "scenes": len({r["file"] for r in records}),
           mode: overall.mean if records else None,
           f"{mode}_low": overall.low if records else None,
           f"{mode}_high": overall.high if records else None,
           "per_type": {t: iv.as_dict() for t, iv in statistics.grouped_means(
               scores, {r["test_id"]: r["type"] for r in records}).items()},
           "per_source": {s: iv.as_dict() for s, iv in statistics.grouped_means(
               scores, {r["test_id"]: r["source"] for r in records}).items()}}
    for name in METRICS:
        values = [r["metrics"][name] for r in records if r["metrics"][name] is not None]
        out[name] = float(np.mean(values)) if values else None
    out["fallback_steps"] = int(sum(r["fallback_steps"] for r in records))
    return out


def closed_loop_report(cfg: Config, checkpoint_dir: str | None, data_dir: str, out_dir: Path, *,
                       planners=("log_replay", "constant_velocity"), reactive: bool = False,
                       batch_size: int = 8, max_scenes: int = 0, num_steps: int = 150,
                       ego: str = "sdc", max_egos: int = 8, tests: str | None = None,
                       lane_half_width: float = rollout.LANE_HALF_WIDTH_M, files=None,
                       xla: str = EVALUATION_PRESET) -> dict:
    """Closed-loop evaluation of several planners (module docstring); returns the JSON dict.

    files: evaluate exactly these inputs (e.g. a held-out split) instead of data_dir's.
    ego, max_egos: which recorded vehicles are the ego (dtpp_jax.eval.ego_tests).
    tests: a benchmark list (train.benchmark) whose tests are run instead (inputs relative
      to data_dir); ego, max_egos, files and max_scenes are then unused.
    lane_half_width: m, the metrics' lane half width where the map gives none (sim.rollout).
    xla: the train.xla_options compiler-option preset of the simulation's jit.
    """
    unknown = [p for p in planners if p not in PLANNERS]
    if unknown:
        raise ValueError(f"unknown planner(s) {unknown}; expected some of {PLANNERS}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    params, origin, cfg = planner_params(cfg, checkpoint_dir, planners)
    if tests:
        entries, failures = load_listed(tests, data_dir, cfg=cfg)
    else:
        entries, failures = load_worlds(data_dir, cfg=cfg, num_steps=num_steps,
                                        max_scenes=max_scenes, ego=ego, max_egos=max_egos,
                                        files=files)
    for file, reason in failures:
        print(f"skipped {file}: {reason}")
    if not entries:
        raise ValueError(f"{data_dir}: no usable ego-test ({len(failures)} skipped)")
    mode = "CL-R" if reactive else "CL-NR"
    report = {"mode": mode, "data": str(data_dir), "params": origin,
              "ego": f"list {tests}" if tests else ego,
              "max_egos": max_egos, "fallback_lane_half_width_m": lane_half_width,
              "skipped": [{"file": f, "reason": r} for f, r in failures], "planners": {}}
    figures, failures_drawn = [], []
    for name in planners:
        records, timing, outputs = simulate_planner(name, cfg, params, entries,
                                                    reactive=reactive, batch_size=batch_size,
                                                    lane_half_width=lane_half_width, xla=xla)
        report["planners"][name] = {"summary": {**aggregate(records, reactive=reactive),
                                                **timing}, "per_test": records}
        worst = sorted(range(len(records)), key=lambda i: records[i]["score"])[:FIGURE_TESTS]
        figures += [_figure_item(entries[i], outputs[i], name) for i in worst]
        if not reactive:
            failing = [i for i in worst if records[i]["score"] < 1.0][:FAILURE_TESTS]
            failures_drawn += failure_items(name, cfg, params, [entries[i] for i in failing],
                                            [outputs[i] for i in failing])
    scores = {name: {r["test_id"]: r["score"] for r in result["per_test"]}
              for name, result in report["planners"].items()}
    report["comparisons"] = [c.as_dict() for c in statistics.all_comparisons(scores)]
    (out_dir / "closed_loop.json").write_text(json.dumps(report, indent=2))
    markdown = report_markdown(report, mode, lane_half_width)
    from dtpp_jax.eval.plots import save_failure_figure, save_rollout_figure

    save_rollout_figure(out_dir / "rollouts.png", figures, columns=FIGURE_TESTS)
    markdown_figures = "\n![rollouts](rollouts.png)\n"
    if failures_drawn:
        save_failure_figure(out_dir / "failures.png", failures_drawn)
        markdown_figures += ("\nThe worst failing tests at the step where the ego first left "
                             "the expert route by more than 2 m (else where it was farthest "
                             "from it), with what the planner saw and chose there:\n\n"
                             "![failures](failures.png)\n")
    (out_dir / "closed_loop.md").write_text(markdown + markdown_figures)
    print(markdown)
    return report


def _figure_item(entry: Entry, out: rollout.ClosedLoopOutput, planner: str) -> dict:
    world = entry.world
    return {"ego": out.ego, "expert": out.expert, "objects": out.objects,
            "objects_valid": out.objects_valid, "lanes": np.asarray(world.lanes),
            "lanes_valid": np.asarray(world.lanes_valid),
            "title": f"{planner}: {entry.test.test_id[:34]} ({entry.kind}) "
                     f"score {float(out.score):.2f}"}


def failure_items(name: str, cfg: Config, params, entries, outputs) -> list[dict]:
    """save_failure_figure items for non-reactive rollouts: each test's rollout with its
    departure step (sim.rollout.departure_step) and the planner's decision there, replanned
    from the rebuilt input (sim.rollout.replay_inputs); the tree planners add their tree."""
    if not entries:
        return []
    tree = name in TREE_PLANNERS
    decide = jax.jit(make_planner(name, cfg=cfg))  # the plan it drove (fallback included)
    expand = jax.jit(lambda p, inputs, key: dtpp_plan(
        p, inputs.scene, cfg=cfg, key=key, prune=name != "dtpp_no_prune",
        weights_override=tpp_cost_weights(cfg=cfg.model) if name == "tpp" else None,
        previous_plan=inputs.previous_plan, previous_valid=inputs.previous_valid)) \
        if tree else None
    items = []
    for entry, out in zip(entries, outputs):
        world = entry.world
        step = rollout.departure_step(out, world)
        inputs = rollout.replay_inputs(world, out, step, scene_cfg=cfg.scene,
                                       planner_cfg=cfg.planner)
        key = jax.random.PRNGKey(step)
        decision = jax.device_get(decide(params, inputs, key))
        route = np.asarray(world.route)[np.asarray(world.route_valid)]
        items.append({**_figure_item(entry, out, name), "step": step, "route": route,
                      "scene": jax.device_get(inputs.scene), "plan": decision.plan,
                      "output": jax.device_get(expand(params, inputs, key)) if tree else None})
    return items


def report_markdown(report: dict, mode: str, lane_half_width: float) -> str:
    """closed_loop.md's title, counts line and tables (overall, per type, paired)."""
    first = next(iter(report["planners"].values()))["summary"]
    head = (f"# Closed loop ({mode}) on {report['data']}\n\n{first['tests']} ego-tests "
            f"(egos: {report['ego']}) from {first['scenes']} scenes, {len(report['skipped'])} "
            f"inputs or tests skipped; DTPP params: {report['params']}; drivable area: lane "
            f"strips of the map's widths ({lane_half_width} m half width where it has none) "
            "and road corridors. Intervals: 95 % bootstrap over tests.\n\n")
    return head + overall_table(report, mode) + "\n" + type_table(report) + "\n" + \
        group_table(report, "per_source", "source") + "\n" + \
        comparison_table(report["comparisons"])


def overall_table(report: dict, mode: str) -> str:
    columns = ["planner", "tests", mode, *METRICS, "scene_steps_per_second", "total_seconds"]
    short = {name: name.replace("ego_", "").replace("_compliance", "")[:18] for name in METRICS}
    lines = ["| " + " | ".join(short.get(c, c) for c in columns) + " |",
             "|" + "---|" * len(columns)]
    for name, result in report["planners"].items():
        s = {"planner": name, **result["summary"]}
        s[mode] = _interval_text(s[mode], s[f"{mode}_low"], s[f"{mode}_high"])
        lines.append("| " + " | ".join(_fmt(s.get(c)) for c in columns) + " |")
    return "\n".join(lines) + "\n"


def type_table(report: dict) -> str:
    order = ego_tests.TYPES.index
    return group_table(report, "per_type", "scenario type", order=order)


def group_table(report: dict, key: str, title: str, order=None) -> str:
    """Markdown table of the summaries' `key` groups (per_type, per_source): tests and each
    planner's mean [95 % CI] per group, groups sorted by `order` (a key function) or name."""
    names = list(report["planners"])
    groups = sorted({g for r in report["planners"].values() for g in r["summary"][key]},
                    key=order)
    lines = [f"| {title} | tests | " + " | ".join(names) + " |",
             "|" + "---|" * (len(names) + 2)]
    for group in groups:
        cells = [report["planners"][n]["summary"][key].get(group) for n in names]
        count = next(c["n"] for c in cells if c)
        lines.append(f"| {group} | {count} | " + " | ".join(
            _interval_text(c["mean"], c["low"], c["high"]) if c else "-" for c in cells) + " |")
    return "\n".join(lines) + "\n"


def comparison_table(comparisons: list[dict]) -> str:
    if not comparisons:
        return ""
    lines = ["| comparison | mean difference [95 % CI] | verdict |", "|---|---|---|"]
    for c in comparisons:
        lines.append(f"| {c['first']} - {c['second']} | " + _interval_text(
            c["difference_mean"], c["difference_low"], c["difference_high"]) +
            f" | {c['verdict']} |")
    return "\n".join(lines) + "\n"


def _interval_text(mean, low, high) -> str:
    return "-" if mean is None else f"{mean:.3f} [{low:.3f}, {high:.3f}]"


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
    add_config_arguments(parser)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--max-scenes", type=int, default=0)
    parser.add_argument("--steps", type=int, default=150)
    add_ego_arguments(parser)
    parser.add_argument("--cpu-devices", type=int, default=1,
                        help="split the CPU into N devices; ego-tests are sharded over them")
    parser.add_argument("--lane-half-width", type=float, default=rollout.LANE_HALF_WIDTH_M,
                        help="m, the lane half width where the map gives none")
    add_xla_argument(parser, "the simulation")
    args = parser.parse_args(argv)
    set_cpu_devices(args.cpu_devices)  # before the first JAX computation
    closed_loop_report(config_from_args(args), args.checkpoint, args.data, Path(args.out),
                       planners=tuple(args.planner.split(",")), reactive=args.reactive,
                       batch_size=args.batch, max_scenes=args.max_scenes, num_steps=args.steps,
                       ego=args.ego, max_egos=args.max_egos, tests=args.tests,
                       lane_half_width=args.lane_half_width, xla=args.xla)


if __name__ == "__main__":
    use_tcmalloc()
    main()

"""The main job for newcomers: data, training, evaluation and a report, in one command.

    python -m train.quickstart [--minutes 30] [--workdir runs/quickstart] [--cache data_cache]

1. generates (or reuses) the built-in default data set: interactive SUMO traffic exported as
   ScenarioNet scenarios, cut into Scene shards (every moving vehicle as ego, 1 s stride);
2. trains the `cpu` configuration for a bounded wall time (checkpoints, metrics, curves);
3. evaluates the trained planner on the held-out scenes against the baselines: open loop on
   their samples, and closed loop (non-reactive, nuPlan's CL-NR metrics) on the held-out
   scenarios themselves (the ones whose scene id falls in the validation split);
4. writes report.md (metrics tables) with plots of planned trees, rollouts and training curves;
   when the repository ships a trained planner (checkpoints/dtpp-cpu), its closed loop on the
   same held-out scenarios sits beside the fresh one.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import configs
from dtpp_jax.config import replace
from train import make_data
from train.train import RunOptions, train
from train.allocator import use_tcmalloc

SOURCE = "scenarionet"  # the make_data source the default set is converted with


def default_dataset(cache: Path, *, num_scenarios: int, seed: int) -> tuple[Path, Path]:
    """SUMO scenarios -> shards, each step reused when already complete.
    Returns (the scenario folder, the shards folder)."""
    from dtpp_jax.data.sumo import ensure_default_dataset

    scenarios = ensure_default_dataset(cache / "sumo_default", num_scenarios=num_scenarios,
                                       seed=seed)
    shards_dir = cache / "sumo_default_shards"
    index_file = shards_dir / "index.json"
    stamp = json.loads((scenarios / "index.json").read_text())
    signature = {"scenarios": str(scenarios), "num_scenarios": num_scenarios, "seed": seed,
                 "files": sorted(f["sha256"] for f in stamp.get("files", []) if "sha256" in f)}
    if index_file.exists() and json.loads(index_file.read_text()).get("origin") == signature:
        return scenarios, shards_dir
    args = make_data.parse_args(["--source", SOURCE, "--input", str(scenarios),
                                 "--out", str(shards_dir), "--all-vehicles", "--stride", "1.0"])
    make_data.build(args, extra={"origin": signature})
    return scenarios, shards_dir


def held_out_scenarios(scenarios: Path, shards_dir: Path) -> tuple[list[Path], list[tuple]]:
    """(the scenario files (.pkl) whose scene id the data set put in its validation split,
    [(file, reason)] for files that could not be read). Scene ids are formed exactly as
    train.make_data forms them (make_data.scene_identity)."""
    from dtpp_jax.data.scenarionet import load_scenario
    from dtpp_jax.data.shards import read_index, split_of

    fraction = read_index(shards_dir)["val_fraction"]
    held_out, unreadable = [], []
    for file in sorted(scenarios.rglob("*.pkl")):
        try:
            scenario = load_scenario(file)
        except (ValueError, KeyError, TypeError, OSError) as err:
            unreadable.append((str(file), f"{type(err).__name__}: {err}"))
            continue
        if split_of(make_data.scene_identity(scenario, file, SOURCE)[1], fraction) == "val":
            held_out.append(file)
    return held_out, unreadable


def closed_loop_section(cfg, checkpoint: Path | None, scenarios: Path, shards_dir: Path,
                        out_dir: Path, planners) -> tuple[dict, list[str]]:
    """CL-NR on the held-out scenarios, written to out_dir (a folder beside the report);
    returns (JSON report, markdown lines). A failure (no held-out scenario, none usable) is
    reported in the lines and the report's "error", never raised."""
    from train.closed_loop import closed_loop_report

    files, unreadable = held_out_scenarios(scenarios, shards_dir)
    head = ["", "## Closed loop (CL-NR) on the held-out scenarios", ""]
    head += [f"- unreadable, skipped: {file}: {reason}" for file, reason in unreadable]
    if not files:
        return {"planners": {}, "error": "no held-out scenario"}, head + [
            "No held-out scenario: closed loop not run."]
    try:
        report = closed_loop_report(cfg, str(checkpoint) if checkpoint else None,
                                    str(scenarios), out_dir, planners=planners, files=files)
    except ValueError as err:
        return {"planners": {}, "error": str(err)}, head + [f"Closed loop not run: {err}"]
    summary = next(iter(report["planners"].values()))["summary"]
    lines = head + [f"{summary['scenes']} scenes ({len(report['skipped'])} skipped); DTPP "
                    f"params: {report['params']}.", ""]
    lines += [f"- skipped {item['file']}: {item['reason']}" for item in report["skipped"]]
    # closed_loop.md is "title, counts line, table + figure"; the report sits in out_dir's
    # parent, so the figure link gains out_dir's name.
    table = (out_dir / "closed_loop.md").read_text().split("\n\n", 2)[-1]
    lines.append(table.replace("](rollouts.png)", f"]({out_dir.name}/rollouts.png)"))
    return report, lines


def shipped_section(cfg, scenarios: Path, shards_dir: Path, workdir: Path) -> list[str]:
    """Markdown lines: the shipped checkpoint (train.export.SHIPPED) on the same held-out
    scenarios, closed loop, beside the freshly trained planner; empty when none is shipped."""
    from train.export import SHIPPED, TRAINING_FILE, is_exported

    if not is_exported(SHIPPED):
        return []
    training = json.loads((SHIPPED / TRAINING_FILE).read_text()) \
        if (SHIPPED / TRAINING_FILE).is_file() else {}
    _, lines = closed_loop_section(cfg, SHIPPED, scenarios, shards_dir,
                                   workdir / "closed_loop_shipped", ("dtpp",))
    lines[1] = "## The shipped checkpoint on the same held-out scenarios (CL-NR)"
    note = training.get("note", "")
    return lines[:2] + ["", f"`{SHIPPED.parent.name}/{SHIPPED.name}`, trained for "
                        f"{training.get('step', '?')} steps. {note}".rstrip()] + lines[2:]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=30.0, help="training wall time")
    parser.add_argument("--workdir", default="runs/quickstart")
    parser.add_argument("--cache", default="data_cache", help="where the default data lives")
    parser.add_argument("--config", default="cpu")
    parser.add_argument("--num-scenarios", type=int, default=24)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--no-closed-loop", action="store_true",
                        help="skip the closed-loop evaluation of the held-out scenarios")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    workdir, cache = Path(args.workdir), Path(args.cache)
    scenarios, data_dir = default_dataset(cache, num_scenarios=args.num_scenarios,
                                          seed=args.seed)
    cfg = replace(configs.load(args.config),
                  **dict(item.split("=", 1) for item in args.set))
    options = RunOptions(time_limit_s=args.minutes * 60, eval_every=250,
                         checkpoint_every=250, log_every=10)
    train(cfg, str(data_dir), str(workdir / "train"), options=options)
    from train.evaluate import open_loop_report

    report = open_loop_report(cfg, str(workdir / "train"), str(data_dir), workdir,
                              planners=("dtpp", "constant_velocity", "idm", "log_replay"))
    if not args.no_closed_loop:
        closed, lines = closed_loop_section(
            cfg, workdir / "train", scenarios, data_dir, workdir / "closed_loop",
            ("dtpp", "constant_velocity", "idm", "pdm_closed", "log_replay"))
        lines += shipped_section(cfg, scenarios, data_dir, workdir)
        with open(workdir / "report.md", "a") as f:
            f.write("\n".join(lines) + "\n")
    else:
        closed = {"planners": {}, "error": "not run (--no-closed-loop)"}
    report = {"open_loop": report, "closed_loop": {
        "error": closed.get("error"),
        **{name: result["summary"] for name, result in closed["planners"].items()}}}
    report["total_minutes"] = (time.perf_counter() - started) / 60
    (workdir / "quickstart.json").write_text(json.dumps(report, indent=2, default=float))
    print(f"report: {workdir / 'report.md'}")


if __name__ == "__main__":
    use_tcmalloc()
    main()

"""The main job for newcomers: data, training, evaluation and a report, in one command.

    python -m train.quickstart [--minutes 30] [--workdir runs/quickstart] [--cache data_cache]

1. generates (or reuses) the built-in default data set: interactive SUMO traffic exported as
   ScenarioNet scenarios, cut into Scene shards (every moving vehicle as ego, 1 s stride);
2. trains the `cpu` configuration for a bounded wall time (checkpoints, metrics, curves);
3. evaluates the trained planner on the held-out scenes against the baselines: open loop on
   their samples, and closed loop (non-reactive, nuPlan's CL-NR metrics) on the held-out
   scenarios themselves (the ones whose scene id falls in the validation split);
4. writes report.md (metrics tables) with plots of planned trees, rollouts and training curves.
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


def default_dataset(cache: Path, *, num_scenarios: int, seed: int) -> Path:
    """SUMO scenarios -> shards, each step reused when already complete."""
    from dtpp_jax.data.sumo import ensure_default_dataset

    scenarios = ensure_default_dataset(cache / "sumo_default", num_scenarios=num_scenarios,
                                       seed=seed)
    shards_dir = cache / "sumo_default_shards"
    index_file = shards_dir / "index.json"
    stamp = json.loads((scenarios / "index.json").read_text())
    signature = {"scenarios": str(scenarios), "num_scenarios": num_scenarios, "seed": seed,
                 "files": sorted(f["sha256"] for f in stamp.get("files", []) if "sha256" in f)}
    if index_file.exists() and json.loads(index_file.read_text()).get("origin") == signature:
        return shards_dir
    args = make_data.parse_args(["--source", "scenarionet", "--input", str(scenarios),
                                 "--out", str(shards_dir), "--all-vehicles", "--stride", "1.0"])
    make_data.build(args, extra={"origin": signature})
    return shards_dir


def held_out_scenarios(scenarios: Path, shards_dir: Path) -> list[Path]:
    """The scenario files (.pkl) whose scene id the data set put in its validation split."""
    from dtpp_jax.data.scenarionet import load_scenario
    from dtpp_jax.data.shards import read_index, split_of

    fraction = read_index(shards_dir)["val_fraction"]
    held_out = []
    for file in sorted(scenarios.rglob("*.pkl")):
        scenario = load_scenario(file)
        dataset = str(scenario.get("metadata", {}).get("dataset", "sumo"))
        if split_of(f"{dataset}:{scenario.get('id', file.stem)}", fraction) == "val":
            held_out.append(file)
    return held_out


def closed_loop_section(cfg, checkpoint: Path, scenarios: Path, shards_dir: Path,
                        out_dir: Path, planners) -> tuple[dict, list[str]]:
    """CL-NR on the held-out scenarios; returns (JSON report, markdown lines)."""
    from train.closed_loop import closed_loop_report

    files = held_out_scenarios(scenarios, shards_dir)
    if not files:
        return {"planners": {}}, ["", "No held-out scenario: closed loop not run."]
    report = closed_loop_report(cfg, str(checkpoint) if checkpoint else None, str(scenarios),
                                out_dir, planners=planners, files=files)
    lines = ["", f"## Closed loop (CL-NR) on the {len(files)} held-out scenarios", "",
             (out_dir / "closed_loop.md").read_text().split("\n\n", 2)[-1].replace(
                 "](rollouts.png)", f"]({(out_dir / 'rollouts.png').resolve()})")]
    return report, lines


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
    data_dir = default_dataset(cache, num_scenarios=args.num_scenarios, seed=args.seed)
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
            cfg, workdir / "train", cache / "sumo_default", data_dir, workdir / "closed_loop",
            ("dtpp", "constant_velocity", "idm", "pdm_closed", "log_replay"))
        report = {"open_loop": report, "closed_loop": {
            name: result["summary"] for name, result in closed["planners"].items()}}
        with open(workdir / "report.md", "a") as f:
            f.write("\n".join(lines) + "\n")
    report["total_minutes"] = (time.perf_counter() - started) / 60
    (workdir / "quickstart.json").write_text(json.dumps(report, indent=2, default=float))
    print(f"report: {workdir / 'report.md'}")


if __name__ == "__main__":
    main()

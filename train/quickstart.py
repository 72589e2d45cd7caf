"""The main job for newcomers: data, training, evaluation and a report, in one command.

    python -m train.quickstart [--minutes 30] [--workdir runs/quickstart] [--cache data_cache]

1. generates (or reuses) the built-in default data set: interactive SUMO traffic exported as
   ScenarioNet scenarios, cut into Scene shards (every moving vehicle as ego, 1 s stride);
2. trains the `cpu` configuration for a bounded wall time (checkpoints, metrics, curves);
3. evaluates the trained planner open loop on the held-out scenes against the baselines;
4. writes report.md (metrics table) with plots of planned trees and training curves.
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
    report["total_minutes"] = (time.perf_counter() - started) / 60
    (workdir / "quickstart.json").write_text(json.dumps(report, indent=2, default=float))
    print(f"report: {workdir / 'report.md'}")


if __name__ == "__main__":
    main()

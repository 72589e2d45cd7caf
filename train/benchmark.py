"""The fixed closed-loop benchmark splits: `sumo-test` (and `sumo-val` for tuning) and
`real-test` (and `real-val`).

    python -m train.benchmark sumo-test --out data/sumo-test     # 100 scenarios, reserved seed
    python -m train.benchmark sumo-val --out data/sumo-val       # 50 scenarios, for tuning
    python -m train.benchmark real-test --data ../shared/data \
        --out configs/benchmarks/real_test.json                 # the list of real ego-tests
    python -m train.closed_loop --data data/sumo-test --ego sdc --planner ... --out runs/st
    python -m train.closed_loop --tests configs/benchmarks/real_test.json --data ../shared/data \
        --planner ... --out runs/rt

SUMO: the scenarios of a reserved seed (shards.SUMO_TEST_SEED, SUMO_VAL_SEED) that training data
never uses (train.make_data refuses them), balanced over the five network kinds (scenario i
is kind i mod 5). Real: every recording whose id hashes into the test part of
dtpp_jax.data.shards.split_of with REAL_TEST_FRACTION (the same split make_data applies, so
its train split never holds a test recording), and in it every eligible recorded vehicle as
the ego (train.closed_loop --ego vehicles, at most --max-egos = 16 per scenario). The list records
each test (input relative to --data, ego, t0, steps, scenario type and tags), so a benchmark
run evaluates exactly the listed tests.
"""
from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import configs
from dtpp_jax.data.shards import (REAL_TEST_FRACTION, REAL_VAL_FRACTION, SUMO_TEST_SEED,
                                  SUMO_VAL_SEED, split_of)
from train import closed_loop, make_data

SUMO_SPLITS = {"sumo-test": (SUMO_TEST_SEED, 100), "sumo-val": (SUMO_VAL_SEED, 50)}
LIST_FORMAT = 1


def real_split(scene_id: str) -> str:
    """"train", "val" or "test" of a real recording (by its scene id)."""
    return split_of(scene_id, REAL_VAL_FRACTION, REAL_TEST_FRACTION)


def build_sumo(split: str, out: str, *, num_scenarios: int | None = None,
               workers: int = 2) -> list[Path]:
    """Generate the scenarios of a reserved SUMO split into `out` (deterministic)."""
    from dtpp_jax.data.sumo import generate_scenarios

    seed, count = SUMO_SPLITS[split]
    return generate_scenarios(out, num_scenarios=num_scenarios or count, seed=seed,
                              workers=workers)


def build_real_list(data_dir: str, out: str, *, split: str = "test", max_egos: int = 16,
                    num_steps: int = 150) -> dict:
    """Select and write the real ego-tests of `split` under data_dir; returns the list."""
    cfg = configs.load("cpu")
    root = Path(data_dir)
    files, foreign = [], []
    for file in closed_loop.scenario_inputs(root):
        try:
            scenario = closed_loop.load_scenario_any(file)
        except (ValueError, KeyError, TypeError, OSError) as err:
            foreign.append({"input": str(file.relative_to(root)),
                            "reason": f"{type(err).__name__}: {err}"})
            continue
        if real_split(make_data.scene_identity(scenario, file)[1]) == split:
            files.append(file)
    entries, failures = closed_loop.load_worlds(root, cfg=cfg, num_steps=num_steps,
                                                ego="vehicles", max_egos=max_egos, files=files)
    tests = [{**e.test.as_dict(), "input": str(Path(e.test.file).relative_to(root)),
              "type": e.kind, "tags": list(e.tags)} for e in entries]
    for t in tests:
        del t["file"]
    listing = {"format": LIST_FORMAT, "split": f"real-{split}", "data": str(data_dir),
               "max_egos": max_egos, "num_steps": num_steps,
               "test_fraction": REAL_TEST_FRACTION, "val_fraction": REAL_VAL_FRACTION,
               "counts": {"tests": len(tests), "inputs": len(files),
                          "per_type": dict(Counter(t["type"] for t in tests)),
                          "per_source": dict(Counter(t["input"].split("/")[0]
                                                     for t in tests))},
               "skipped": foreign + [{"input": f, "reason": r} for f, r in failures],
               "tests": tests}
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(json.dumps(listing, indent=1) + "\n")
    return listing


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("split", choices=(*SUMO_SPLITS, "real-test", "real-val"))
    parser.add_argument("--out", required=True, help="folder (SUMO) or list file (real)")
    parser.add_argument("--data", help="real: the folder of recorded scenarios")
    parser.add_argument("--num-scenarios", type=int, help="SUMO: override the split's size")
    parser.add_argument("--max-egos", type=int, default=16, help="real: tests per scenario")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    if args.split in SUMO_SPLITS:
        files = build_sumo(args.split, args.out, num_scenarios=args.num_scenarios,
                           workers=args.workers)
        print(f"{args.out}: {len(files)} {args.split} scenarios")
        return
    if not args.data:
        parser.error(f"{args.split} needs --data (the folder of recorded scenarios)")
    listing = build_real_list(args.data, args.out, split=args.split.split("-")[1],
                              max_egos=args.max_egos)
    print(f"{args.out}: {listing['counts']}")


if __name__ == "__main__":
    main()

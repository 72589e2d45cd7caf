"""Compare planners evaluated in separate closed-loop runs, on the ego-tests they share.

    python -m train.compare_runs runs/final/sumo_test_nr runs/dtpp_sumo_test_nr \
        --out runs/compare_sumo_test_nr [--rename dtpp=dtpp-2h]

Each argument is an output folder of train.closed_loop (its closed_loop.json), all in the
same mode (CL-NR or CL-R). Every planner of every run is restricted to the tests that all
runs hold (matched by test id), re-aggregated there (means with 95 % bootstrap intervals, per
type and source) and compared pairwise (paired bootstrap differences). The planners' timings
are those of their own runs. A planner name found in two runs keeps the first; --rename
OLD=NEW renames one run's planner (applied in argument order, to the first not yet renamed).
Writes closed_loop.json and closed_loop.md to --out.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from dtpp_jax.eval import statistics
from train.closed_loop import aggregate, report_markdown

TIMING_KEYS = ("scene_steps_per_second", "total_seconds", "first_call_seconds",
               "warm_scene_steps_per_second", "devices")


def load_run(folder) -> dict:
    """The closed_loop.json of a train.closed_loop output folder; a clear error if absent."""
    path = Path(folder) / "closed_loop.json"
    if not path.is_file():
        raise FileNotFoundError(f"{folder}: no closed_loop.json (not a train.closed_loop output)")
    return json.loads(path.read_text())


def merge_runs(runs: list[dict], renames: dict[str, list[str]] | None = None) -> dict:
    """One report dict (closed_loop.json's layout) of the planners of `runs` on their common
    tests. renames: {old: [new, ...]}, consumed in run order."""
    modes = {run["mode"] for run in runs}
    if len(modes) != 1:
        raise ValueError(f"runs of different modes cannot be compared: {sorted(modes)}")
    (mode,) = modes
    renames = {k: list(v) for k, v in (renames or {}).items()}
    common = set.intersection(*[{r["test_id"] for result in run["planners"].values()
                                 for r in result["per_test"]} for run in runs])
    if not common:
        raise ValueError("the runs share no ego-test")
    planners = {}
    for run in runs:
        for name, result in run["planners"].items():
            name = renames[name].pop(0) if renames.get(name) else name
            if name in planners:
                continue
            records = [r for r in result["per_test"] if r["test_id"] in common]
            timing = {k: result["summary"][k] for k in TIMING_KEYS if k in result["summary"]}
            planners[name] = {"summary": {**aggregate(records, reactive=mode == "CL-R"),
                                          **timing}, "per_test": records}
    scores = {name: {r["test_id"]: r["score"] for r in result["per_test"]}
              for name, result in planners.items()}
    return {"mode": mode, "data": " + ".join(sorted({run["data"] for run in runs})),
            "params": "; ".join(sorted({run["params"] for run in runs})),
            "ego": " / ".join(sorted({str(run["ego"]) for run in runs})),
            "skipped": [], "common_tests": len(common), "planners": planners,
            "comparisons": [c.as_dict() for c in statistics.all_comparisons(scores)],
            "lane_half_width": runs[0].get("fallback_lane_half_width_m")}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="train.closed_loop output folders")
    parser.add_argument("--out", required=True)
    parser.add_argument("--rename", action="append", default=[], metavar="OLD=NEW")
    args = parser.parse_args(argv)
    renames: dict[str, list[str]] = {}
    for item in args.rename:
        old, new = item.split("=", 1)
        renames.setdefault(old, []).append(new)
    report = merge_runs([load_run(folder) for folder in args.runs], renames)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "closed_loop.json").write_text(json.dumps(report, indent=2))
    markdown = report_markdown(report, report["mode"], report["lane_half_width"])
    (out / "closed_loop.md").write_text(markdown)
    print(markdown)


if __name__ == "__main__":
    main()

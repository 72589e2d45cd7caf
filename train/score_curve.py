"""Closed-loop score against training time: a table and a plot from closed-loop runs of a
planner's checkpoints, with the baselines of a reference run on the same tests.

    python -m train.score_curve --point 30=runs/curve/m30 --point 60=runs/curve/m60 \
        --baselines runs/final/sumo_val_nr --planner dtpp --out docs/figures/score_curve

Each --point MINUTES=FOLDER is a train.closed_loop output (closed_loop.json) of the planner
`--planner` with the checkpoint saved after MINUTES of training. The baselines' per-test
scores are restricted to the tests of the points (train.compare_runs), so every row is on the
same tests. Writes OUT.md (mean [95 % CI] per point and baseline) and OUT.png.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from train.compare_runs import load_run, merge_runs


def curve_rows(points: list[tuple[float, dict]], planner: str, baselines: dict | None):
    """([(minutes, mean, low, high)], {baseline: (mean, low, high)}, mode) on the tests that
    every point (and the baseline run) holds."""
    runs = [run for _, run in points] + ([baselines] if baselines else [])
    renames = {planner: [f"{planner}@{m:g}" for m, _ in points]}
    merged = merge_runs(runs, renames)
    mode = merged["mode"]
    rows = []
    for minutes, _ in points:
        s = merged["planners"][f"{planner}@{minutes:g}"]["summary"]
        rows.append((minutes, s[mode], s[f"{mode}_low"], s[f"{mode}_high"]))
    named = {name: (r["summary"][mode], r["summary"][f"{mode}_low"], r["summary"][f"{mode}_high"])
             for name, r in merged["planners"].items() if "@" not in name}
    return rows, named, mode, merged["common_tests"]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--point", action="append", required=True, metavar="MINUTES=FOLDER")
    parser.add_argument("--baselines", help="a train.closed_loop output with the baselines")
    parser.add_argument("--planner", default="dtpp")
    parser.add_argument("--title", default="")
    parser.add_argument("--out", required=True, help="output path without suffix")
    args = parser.parse_args(argv)
    points = sorted((float(m), load_run(folder))
                    for m, folder in (p.split("=", 1) for p in args.point))
    rows, baselines, mode, tests = curve_rows(
        points, args.planner, load_run(args.baselines) if args.baselines else None)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"| training time (min) | {args.planner} {mode} [95 % CI] |", "|---|---|"]
    lines += [f"| {m:g} | {v:.3f} [{lo:.3f}, {hi:.3f}] |" for m, v, lo, hi in rows]
    lines += [f"| ({name}) | {v:.3f} [{lo:.3f}, {hi:.3f}] |"
              for name, (v, lo, hi) in baselines.items()]
    table = "\n".join(lines) + f"\n\n{tests} ego-tests. {args.title}\n"
    out.with_suffix(".md").write_text(table)
    _plot(out.with_suffix(".png"), rows, baselines, mode, args.planner, args.title, tests)
    print(table)


def _plot(path: Path, rows, baselines, mode: str, planner: str, title: str, tests: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    minutes = [r[0] for r in rows]
    ax.errorbar(minutes, [r[1] for r in rows],
                yerr=[[r[1] - r[2] for r in rows], [r[3] - r[1] for r in rows]],
                fmt="o-", color="k", capsize=3, label=planner)
    for (name, (v, lo, hi)), colour in zip(baselines.items(), plt.cm.tab10.colors):
        ax.axhline(v, color=colour, ls="--", lw=1, label=name)
        ax.axhspan(lo, hi, color=colour, alpha=0.08)
    ax.set_xlabel("training time (min)")
    ax.set_ylabel(f"{mode} (mean, 95 % CI)")
    ax.set_ylim(0, 1.02)
    ax.set_title(f"{title} ({tests} ego-tests)".strip(), fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()

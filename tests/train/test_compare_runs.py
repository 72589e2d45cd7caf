"""Comparing planners of separate closed-loop runs on the tests they share."""
import json

import pytest

from train import compare_runs

METRIC_NAMES = __import__("dtpp_jax.sim.metrics", fromlist=["METRICS"]).METRICS


def _record(test_id, score, source="sumo"):
    return {"test_id": test_id, "file": test_id.split("/")[0], "type": "free", "source": source,
            "score": score, "metrics": {m: score for m in METRIC_NAMES}, "fallback_steps": 0}


def _run(tmp_path, name, mode, planners):
    folder = tmp_path / name
    folder.mkdir()
    report = {"mode": mode, "data": "d", "params": "none", "ego": "sdc",
              "fallback_lane_half_width_m": 1.75,
              "planners": {p: {"summary": {"scene_steps_per_second": 10.0},
                               "per_test": [_record(t, s) for t, s in tests.items()]}
                           for p, tests in planners.items()}}
    (folder / "closed_loop.json").write_text(json.dumps(report))
    return folder


def test_planners_are_compared_on_the_common_tests_only(tmp_path):
    first = _run(tmp_path, "a", "CL-NR", {"idm": {"s/1": 1.0, "s/2": 0.0, "s/3": 1.0}})
    second = _run(tmp_path, "b", "CL-NR", {"dtpp": {"s/1": 1.0, "s/2": 1.0, "x/9": 0.0},
                                           "idm": {"s/1": 0.0, "s/2": 0.0}})
    report = compare_runs.merge_runs([compare_runs.load_run(first),
                                      compare_runs.load_run(second)])
    assert report["common_tests"] == 2
    assert list(report["planners"]) == ["idm", "dtpp"]  # the first run's idm is kept
    assert report["planners"]["idm"]["summary"]["CL-NR"] == pytest.approx(0.5)
    assert report["planners"]["dtpp"]["summary"]["CL-NR"] == pytest.approx(1.0)
    (pair,) = report["comparisons"]
    assert (pair["first"], pair["second"]) == ("idm", "dtpp")
    renamed = compare_runs.merge_runs([compare_runs.load_run(first),
                                       compare_runs.load_run(second)],
                                      {"idm": ["idm-a", "idm-b"]})
    assert list(renamed["planners"]) == ["idm-a", "dtpp", "idm-b"]
    assert renamed["planners"]["idm-b"]["summary"]["CL-NR"] == pytest.approx(0.0)


def test_runs_of_different_modes_or_without_shared_tests_are_refused(tmp_path):
    nr = _run(tmp_path, "nr", "CL-NR", {"idm": {"s/1": 1.0}})
    r = _run(tmp_path, "r", "CL-R", {"idm": {"s/1": 1.0}})
    other = _run(tmp_path, "o", "CL-NR", {"idm": {"t/1": 1.0}})
    with pytest.raises(ValueError, match="different modes"):
        compare_runs.merge_runs([compare_runs.load_run(nr), compare_runs.load_run(r)])
    with pytest.raises(ValueError, match="share no ego-test"):
        compare_runs.merge_runs([compare_runs.load_run(nr), compare_runs.load_run(other)])
    with pytest.raises(FileNotFoundError, match="no closed_loop.json"):
        compare_runs.load_run(tmp_path)


def test_score_curve_puts_every_point_and_baseline_on_the_same_tests(tmp_path):
    from train import score_curve

    early = _run(tmp_path, "m30", "CL-NR", {"dtpp": {"s/1": 0.0, "s/2": 0.0, "s/3": 1.0}})
    late = _run(tmp_path, "m60", "CL-NR", {"dtpp": {"s/1": 1.0, "s/2": 1.0, "s/3": 1.0}})
    base = _run(tmp_path, "base", "CL-NR", {"idm": {"s/1": 1.0, "s/2": 0.0, "s/9": 0.0}})
    out = tmp_path / "curve"
    score_curve.main(["--point", f"60={late}", "--point", f"30={early}", "--baselines", str(base),
                      "--out", str(out)])
    table = out.with_suffix(".md").read_text()
    assert "| 30 | 0.000 [" in table and "| 60 | 1.000 [" in table
    assert table.index("| 30 |") < table.index("| 60 |")
    assert "| (idm) | 0.500 [" in table and "2 ego-tests" in table
    assert out.with_suffix(".png").stat().st_size > 5_000

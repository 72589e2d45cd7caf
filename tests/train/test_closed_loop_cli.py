"""The closed-loop CLI on ego-tests: --ego vehicles runs every eligible recorded vehicle,
reports each test with its type, intervals and paired comparisons, and gives the same scores
with the tests sharded over 2 CPU devices as on one."""
import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "eval"))
from ego_builders import road_tracks, scenario  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def scenario_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scenes")
    for name in ("road_a", "road_b"):
        (folder / f"{name}.pkl").write_bytes(pickle.dumps(scenario(road_tracks(), name=name),
                                                          protocol=4))
    return folder


def _run(scenario_dir, out, *extra):
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    cmd = [sys.executable, "-m", "train.closed_loop", "--data", str(scenario_dir),
           "--out", str(out), "--planner", "log_replay,constant_velocity", "--steps", "60",
           "--ego", "vehicles", "--batch", "4", *extra]
    result = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    return json.loads((out / "closed_loop.json").read_text())


@pytest.mark.slow
def test_vehicles_as_egos_intervals_and_sharding(scenario_dir, tmp_path):
    one = _run(scenario_dir, tmp_path / "one")
    per_test = one["planners"]["log_replay"]["per_test"]
    ids = sorted(r["test_id"] for r in per_test)
    assert ids == sorted(f"{s}/{e}" for s in ("road_a", "road_b")
                         for e in ("ego", "a", "late", "gappy"))
    assert all(r["steps"] == 60 and r["type"] in r["tags"] for r in per_test)
    summary = one["planners"]["log_replay"]["summary"]
    assert summary["tests"] == 8 and summary["scenes"] == 2
    assert summary["CL-NR_low"] <= summary["CL-NR"] <= summary["CL-NR_high"]
    assert sum(t["n"] for t in summary["per_type"].values()) == 8
    assert list(summary["per_source"]) == ["test"] and summary["per_source"]["test"]["n"] == 8
    assert all(r["source"] == "test" for r in per_test)
    (comparison,) = one["comparisons"]
    assert (comparison["first"], comparison["second"]) == ("log_replay", "constant_velocity")
    assert comparison["verdict"] in ("tie", "log_replay better", "constant_velocity better")
    table = (tmp_path / "one" / "closed_loop.md").read_text()
    assert "8 ego-tests (egos: vehicles) from 2 scenes" in table and "[" in table
    assert "| scenario type |" in table and "| source | tests |" in table
    assert "| log_replay - constant_velocity |" in table

    two = _run(scenario_dir, tmp_path / "two", "--cpu-devices", "2")
    assert two["planners"]["log_replay"]["summary"]["devices"] == 2
    for name in ("log_replay", "constant_velocity"):
        first = {r["test_id"]: r["score"] for r in one["planners"][name]["per_test"]}
        second = {r["test_id"]: r["score"] for r in two["planners"][name]["per_test"]}
        assert first.keys() == second.keys()
        assert all(abs(first[k] - second[k]) < 1e-6 for k in first), (first, second)


def test_benchmark_list_runs_exactly_its_tests(scenario_dir, tmp_path):
    import configs
    from train import closed_loop

    listing = {"format": 1, "tests": [
        {"input": "road_b.pkl", "scenario_id": "road_b", "ego_id": "late", "is_sdc": False,
         "t0": 60, "steps": 70},
        {"input": "road_a.pkl", "scenario_id": "road_a", "ego_id": "ego", "is_sdc": True,
         "t0": 20, "steps": 60},
        {"input": "missing.pkl", "scenario_id": "x", "ego_id": "ego", "is_sdc": True,
         "t0": 20, "steps": 60}]}
    path = tmp_path / "list.json"
    path.write_text(json.dumps(listing))
    entries, failures = closed_loop.load_listed(path, scenario_dir, cfg=configs.load("tiny"))
    assert [(e.test.test_id, e.test.t0, e.steps) for e in entries] == [
        ("road_b/late", 60, 70), ("road_a/ego", 20, 60)]
    assert len(failures) == 1 and "missing.pkl" in failures[0][0]
    path.write_text("[]")
    with pytest.raises(ValueError, match="not a benchmark list"):
        closed_loop.load_listed(path, scenario_dir, cfg=configs.load("tiny"))


def test_failing_tests_are_drawn_with_the_decision_at_the_departure_step(scenario_dir,
                                                                        tmp_path):
    import configs
    import numpy as np
    from dtpp_jax import model
    from dtpp_jax.sim import rollout
    from train import closed_loop
    import jax

    cfg = configs.load("tiny")
    entries, _ = closed_loop.load_worlds(scenario_dir, cfg=cfg, num_steps=20, ego="sdc")
    params = model.init_params(jax.random.PRNGKey(0), cfg)
    _, _, outputs = closed_loop.simulate_planner("constant_velocity", cfg, None, entries[:1],
                                                 reactive=False, batch_size=1)
    (item,) = closed_loop.failure_items("dtpp", cfg, params, entries[:1], [outputs[0]])
    assert item["step"] == rollout.departure_step(outputs[0], entries[0].world)
    assert 0 <= item["step"] < 20 and item["plan"].shape == (cfg.scene.future_steps, 3)
    assert np.all(np.isfinite(item["plan"])) and item["output"] is not None
    assert item["route"].shape[1] == 2 and len(item["route"]) > 0
    (cv,) = closed_loop.failure_items("constant_velocity", cfg, None, entries[:1],
                                      [outputs[0]])
    assert cv["output"] is None and np.all(np.isfinite(cv["plan"]))
    from dtpp_jax.eval.plots import save_failure_figure

    save_failure_figure(tmp_path / "failures.png", [item, cv])
    assert (tmp_path / "failures.png").stat().st_size > 10_000

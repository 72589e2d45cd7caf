"""The quickstart's held-out closed loop: the scenarios it picks are exactly the scenes of
the data set's validation split, and the closed-loop section reports them."""
import numpy as np
import pytest

pytest.importorskip("libsumo", reason="optional SUMO extra not installed (pip install -e .[sumo])")

import configs  # noqa: E402
from dtpp_jax.data import shards  # noqa: E402
from dtpp_jax.data.scenarionet import load_scenario  # noqa: E402
from dtpp_jax.data.sumo import generate_scenarios  # noqa: E402
from train import make_data, quickstart  # noqa: E402

pytestmark = pytest.mark.sumo


@pytest.fixture(scope="module")
def sumo_set(tmp_path_factory):
    root = tmp_path_factory.mktemp("quickstart")
    scenarios = root / "scenarios"
    generate_scenarios(scenarios, num_scenarios=4, seed=3, duration_s=12.0, warmup_s=40.0,
                       kinds=("arterial", "merge"), progress=False)
    out = root / "shards"
    make_data.build(make_data.parse_args(["--source", "scenarionet", "--input", str(scenarios),
                                          "--out", str(out), "--val-fraction", "0.5",
                                          "--all-vehicles", "--stride", "2.0"]))
    return scenarios, out


def test_held_out_scenarios_are_the_validation_scenes(sumo_set):
    scenarios, out = sumo_set
    held_out, unreadable = quickstart.held_out_scenarios(scenarios, out)
    assert not unreadable
    ids = {f"{sd['metadata'].get('dataset', 'sumo')}:{sd['id']}"
           for sd in map(load_scenario, held_out)}
    val = shards.load_split(out, "val") if shards.read_index(out)["samples"]["val"] else None
    assert ids == (set(np.unique(val.scene_ids)) if val is not None else set())
    assert len(held_out) < len(list(scenarios.rglob("*.pkl")))
    # Simulated traffic: every scene that is not held out trains (no real-test share).
    assert shards.read_index(out)["samples"]["test"] == 0


def test_closed_loop_section_reports_the_held_out_scenes(sumo_set, tmp_path):
    scenarios, out = sumo_set
    held_out, _ = quickstart.held_out_scenarios(scenarios, out)
    if not held_out:
        pytest.skip("this seed put no scenario in the validation split")
    report, lines = quickstart.closed_loop_section(
        configs.load("tiny"), None, scenarios, out, tmp_path, ("constant_velocity",))
    summary = report["planners"]["constant_velocity"]["summary"]
    assert summary["scenes"] == len(held_out)
    assert 0.0 <= summary["CL-NR"] <= 1.0
    assert any("CL-NR" in line for line in lines)
    assert any(f"{len(held_out)} scenes (0 skipped)" in line for line in lines)
    assert (tmp_path / "rollouts.png").exists()


def test_closed_loop_section_reports_failures_instead_of_raising(sumo_set, tmp_path):
    scenarios, out = sumo_set
    held_out, _ = quickstart.held_out_scenarios(scenarios, out)
    bad = tmp_path / "scenarios"
    bad.mkdir()
    for file in held_out:  # the held-out files, corrupted; plus one unreadable extra file
        (bad / file.name).write_bytes(file.read_bytes()[:100])
    report, lines = quickstart.closed_loop_section(
        configs.load("tiny"), None, bad, out, tmp_path / "cl", ("constant_velocity",))
    assert report["planners"] == {} and report["error"]
    assert any("unreadable, skipped" in line for line in lines) or not held_out


def test_shipped_checkpoint_is_reported_beside_the_fresh_one(sumo_set, tmp_path, monkeypatch):
    import jax
    from dtpp_jax import model
    from train import export

    scenarios, out = sumo_set
    if not quickstart.held_out_scenarios(scenarios, out)[0]:
        pytest.skip("this seed put no scenario in the validation split")
    cfg = configs.load("tiny")
    monkeypatch.setattr(export, "SHIPPED", tmp_path / "absent")
    assert quickstart.shipped_section(cfg, scenarios, out, tmp_path) == []
    shipped = tmp_path / "shipped"
    export.export(model.init_params(jax.random.PRNGKey(1), cfg), cfg, shipped,
                  {"step": 12, "note": "a test export."})
    monkeypatch.setattr(export, "SHIPPED", shipped)
    lines = quickstart.shipped_section(cfg, scenarios, out, tmp_path)
    assert lines[1].startswith("## The shipped checkpoint")
    assert any("trained for 12 steps. a test export." in line for line in lines)
    assert "\n| dtpp |" in "\n".join(lines)
    assert (tmp_path / "closed_loop_shipped" / "closed_loop.json").exists()

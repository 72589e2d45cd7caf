"""Exported planners: parameters and config round trip, clear refusals, the default folder."""
import json

import jax
import numpy as np
import pytest

import configs
from dtpp_jax import model
from dtpp_jax.config import replace, to_dict
from dtpp_jax.model.kernels import resolve_config
from train import cli_common, export


@pytest.fixture(scope="module")
def tiny():
    cfg = configs.load("tiny")
    return cfg, model.init_params(jax.random.PRNGKey(3), cfg)


def test_round_trip_is_exact_and_keeps_the_config(tmp_path, tiny):
    cfg, params = tiny
    export.export(params, cfg, tmp_path, {"step": 7})
    assert export.is_exported(tmp_path)
    loaded, loaded_cfg = export.load_exported(tmp_path)
    assert to_dict(loaded_cfg) == to_dict(cfg)
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(loaded)):
        np.testing.assert_array_equal(np.asarray(a), b)
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(loaded)


def test_machine_numerics_are_left_to_the_loading_machine(tmp_path, tiny):
    cfg, params = tiny
    export.export(params, cfg, tmp_path, {}, machine_numerics=True)
    stored = json.loads((tmp_path / export.CONFIG_FILE).read_text())["model"]
    assert (stored["compute_dtype"], stored["kernels"]) == ("auto", "auto")
    _, loaded_cfg = export.load_exported(tmp_path)
    assert to_dict(loaded_cfg) == to_dict(resolve_config(replace(
        cfg, **{"model.compute_dtype": "auto", "model.kernels": "auto"})))


def test_params_of_another_model_are_refused_with_the_leaf_named(tmp_path, tiny):
    cfg, params = tiny
    export.export(params, cfg, tmp_path, {})
    wider = replace(cfg, **{"model.dim": 48})
    (tmp_path / export.CONFIG_FILE).write_text(json.dumps(to_dict(wider)))
    with pytest.raises(ValueError, match=r"params\.msgpack: .* has shape"):
        export.load_exported(tmp_path)


def test_evaluation_takes_model_and_scene_from_the_checkpoint(tmp_path, tiny):
    cfg, params = tiny
    export.export(params, cfg, tmp_path, {})
    preset = configs.load("cpu")
    _, merged = cli_common.load_params(str(tmp_path), preset)
    assert merged.model == cfg.model and merged.scene == cfg.scene
    assert merged.optim == preset.optim


def test_no_checkpoint_means_the_shipped_one_when_it_exists(tmp_path, tiny, monkeypatch,
                                                            capsys):
    cfg, params = tiny
    export.export(params, cfg, tmp_path, {})
    monkeypatch.setattr(cli_common, "SHIPPED", tmp_path)
    _, origin, used = cli_common.planner_params(configs.load("cpu"), None, ["dtpp"])
    assert "shipped" in origin and used.model == cfg.model
    assert str(tmp_path) in capsys.readouterr().out
    monkeypatch.setattr(cli_common, "SHIPPED", tmp_path / "absent")
    _, origin, _ = cli_common.planner_params(cfg, None, ["dtpp"])
    assert origin.startswith("UNTRAINED")
    assert cli_common.planner_params(cfg, None, ["idm"])[:2] == (None, "none")


def test_training_minutes_span_the_metrics_log(tmp_path):
    assert export.training_minutes(tmp_path / "metrics.jsonl") is None
    rows = [{"step": 10, "time": 1000.0}, {"step": 20, "time": 1600.0},
            {"step": 20, "split": "val", "time": 1630.0}]
    (tmp_path / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    assert export.training_minutes(tmp_path / "metrics.jsonl") == pytest.approx(10.5)

"""The shipped planner (checkpoints/dtpp-cpu): it loads, within the size limit, and plans a
real-test scene (one training never saw) close to what the recorded driver did."""
import functools
import json

import jax
import numpy as np

from dtpp_jax.data import scenarionet as sn
from dtpp_jax.planner.plan import plan
from shared_data import SCENARIONET_DIR, require
from train import export
from train.xla_options import compiler_options

# A nuScenes scene of the real-test split (configs/benchmarks/real_test.json).
SCENE = "nuscenes/sd_nuscenes_scene-0103.pkl"


def test_shipped_checkpoint_is_small_and_records_how_it_was_trained():
    assert export.is_exported(export.SHIPPED)
    size = sum(f.stat().st_size for f in export.SHIPPED.iterdir())
    assert size < 10e6
    training = json.loads((export.SHIPPED / export.TRAINING_FILE).read_text())
    assert training["command"].startswith("python -m train.train") and training["data"]
    assert training["minutes"] >= 120


def test_shipped_checkpoint_plans_a_real_test_scene_like_the_driver():
    path = require(SCENARIONET_DIR / SCENE)
    listed = json.loads((export.SHIPPED.parents[1] / "configs" / "benchmarks" /
                         "real_test.json").read_text())
    assert any(t["input"].endswith(SCENE) for t in listed["tests"])  # never trained on
    params, cfg = export.load_exported(export.SHIPPED)
    sample = sn.scenario_samples(sn.load_scenario(path), start_index=20,
                                 scene_cfg=cfg.scene, planner_cfg=cfg.planner)[0]
    out = jax.jit(functools.partial(plan, cfg=cfg),
                  compiler_options=compiler_options("individual_dot"))(params, sample.scene)
    planned = np.asarray(out.plan)
    assert planned.shape == (cfg.scene.future_steps, 3) and np.all(np.isfinite(planned))
    assert bool(out.tree.plan_complete)
    truth = np.asarray(sample.truth.ego_future)
    error_3s = np.linalg.norm(planned[29, :2] - truth[29, :2])
    assert error_3s < 2.0, f"3 s endpoint {error_3s:.2f} m from the recorded driver's"

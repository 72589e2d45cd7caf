"""The shipped planner (checkpoints/dtpp-cpu): it loads, within the size limit, and plans a
real-test scene (one training never saw) closer to the recorded driver than an
untrained planner does."""
import functools
import json

import jax
import numpy as np

from dtpp_jax import model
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


def test_shipped_checkpoint_plans_a_real_test_scene_closer_to_the_driver_than_untrained():
    path = require(SCENARIONET_DIR / SCENE)
    listed = json.loads((export.SHIPPED.parents[1] / "configs" / "benchmarks" /
                         "real_test.json").read_text())
    assert any(t["input"].endswith(SCENE) for t in listed["tests"])  # never trained on
    params, cfg = export.load_exported(export.SHIPPED)
    samples = sn.scenario_samples(sn.load_scenario(path), stride_s=2.0, scene_cfg=cfg.scene,
                                  planner_cfg=cfg.planner)
    scenes = jax.tree_util.tree_map(lambda *x: np.stack(x), *[s.scene for s in samples])
    truth = np.stack([s.truth.ego_future for s in samples])
    planner = jax.jit(jax.vmap(functools.partial(plan, cfg=cfg), in_axes=(None, 0)),
                      compiler_options=compiler_options("individual_dot"))

    def error_3s(p):  # m, mean over the windows of the 3 s endpoint's distance to the log
        out = planner(p, scenes)
        assert np.all(np.isfinite(np.asarray(out.plan))) and np.all(out.tree.plan_complete)
        return float(np.linalg.norm(np.asarray(out.plan)[:, 29, :2] - truth[:, 29, :2],
                                    axis=-1).mean())

    trained = error_3s(params)
    untrained = error_3s(model.init_params(jax.random.PRNGKey(0), cfg))
    assert len(samples) >= 4 and trained < 0.9 * untrained, (trained, untrained)

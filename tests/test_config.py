"""dtpp_jax.config: the sections of one Config (simulator, world, open-loop score and
baselines included), dotted overrides, and configs saved before a section existed."""
import json

import pytest

import configs
from dtpp_jax import config as config_lib
from dtpp_jax.config_eval import BaselineConfig, OpenLoopConfig
from dtpp_jax.config_sim import SimConfig, WorldConfig

NEW_SECTIONS = ("sim", "world", "open_loop", "baselines")


@pytest.mark.parametrize("name", ["paper", "reference", "cpu", "tiny"])
def test_presets_round_trip_through_json_and_stay_hashable(name):
    cfg = configs.load(name)
    assert (cfg.sim, cfg.world, cfg.open_loop, cfg.baselines) == (
        SimConfig(), WorldConfig(), OpenLoopConfig(), BaselineConfig())
    record = json.loads(json.dumps(config_lib.to_dict(cfg)))
    assert config_lib.from_dict(record) == cfg
    hash(cfg)


def test_a_config_saved_without_the_new_sections_loads_with_their_defaults():
    cfg = configs.load("tiny")
    record = json.loads(json.dumps(config_lib.to_dict(cfg)))
    old = {k: v for k, v in record.items() if k not in NEW_SECTIONS}
    del old["model"]["attention_dropout"]  # a key added to an old section later
    loaded = config_lib.from_dict(old)
    assert loaded == cfg
    with pytest.raises(KeyError, match="no_such_key"):
        config_lib.from_dict(dict(record, no_such_key=1))


def test_dotted_overrides_reach_nested_sections():
    cfg = config_lib.replace(configs.load("tiny"), **{
        "sim.tracker.lateral_r": "2.0", "world.max_objects": "64",
        "open_loop.horizons": "3,8", "baselines.idm.min_gap": "2"})
    assert cfg.sim.tracker.lateral_r == 2.0 and cfg.world.max_objects == 64
    assert cfg.open_loop.horizons == (3.0, 8.0) and cfg.baselines.idm.min_gap == 2.0
    assert config_lib.from_dict(json.loads(json.dumps(config_lib.to_dict(cfg)))) == cfg
    with pytest.raises(KeyError, match="tracker"):
        config_lib.replace(cfg, **{"sim.tracker.no_such_gain": "1"})

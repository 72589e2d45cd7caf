"""Interactive traffic from SUMO, exported as ScenarioNet-format scenarios.

Needs the optional extra: pip install -e .[sumo] (eclipse-sumo, libsumo, sumolib).

  generate_scenarios(out_dir, *, num_scenarios, seed, kinds=KINDS, duration_s=20.0, ...)
      -> list[Path]   one pickle per scenario + index.json, deterministic in seed
  ensure_default_dataset(cache_dir) -> Path   the built-in data set (24 x 20 s), made once
"""
from dtpp_jax.data.sumo.binaries import SumoToolError, SumoUnavailableError
from dtpp_jax.data.sumo.generate import (DEFAULT_DATASET, INDEX_FILE, ensure_default_dataset,
                                         generate_scenarios)
from dtpp_jax.data.sumo.networks import KINDS
from dtpp_jax.data.sumo.scenario import NoEgoError

__all__ = ["DEFAULT_DATASET", "INDEX_FILE", "KINDS", "NoEgoError", "SumoToolError",
           "SumoUnavailableError", "ensure_default_dataset", "generate_scenarios"]

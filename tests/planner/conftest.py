"""Planner test fixtures: the golden sampler paths in the Scene layout."""
import numpy as np
import pytest

from planner_helpers import GOLDEN_PATH_KEYS, pad_paths


@pytest.fixture(scope="session")
def golden_paths32(golden_sampler):
    """The golden paths A, B, C cast to float32 (as the reference does), unpadded."""
    return [golden_sampler[k].astype(np.float32) for k in GOLDEN_PATH_KEYS]


@pytest.fixture(scope="session")
def golden_case_paths(golden_sampler):
    """Per golden case: paths (24, 3, S, 4) f32 and valid (24, 3, S) bool, in case order."""
    sets = golden_sampler["config/path_sets"]
    rows = [golden_sampler[k] for k in GOLDEN_PATH_KEYS]
    out = [pad_paths([rows[i] for i in sets[ps] if i >= 0])
           for ps in golden_sampler["case/path_set"]]
    return np.stack([p for p, _ in out]), np.stack([v for _, v in out])

"""Where the shared real data and golden files live (skip cleanly when absent)."""
import os
from pathlib import Path

import pytest

SHARED = Path(os.environ.get("DTPP_SHARED", Path(__file__).resolve().parents[2] / "shared"))
GOLDEN = SHARED / "golden"
DATA = SHARED / "data"
NUPLAN_DIR = DATA / "nuplan_dtpp"
SCENARIONET_DIR = DATA / "scenarionet"


def require(path: Path) -> Path:
    """Skip (with the reason) when a shared file or folder is absent."""
    if not path.exists():
        pytest.skip(f"shared data not present: {path} (set DTPP_SHARED to its folder)")
    return path

import os
import sys
from pathlib import Path

import pytest

TRAINING = Path(__file__).resolve().parents[1]
REPO = TRAINING.parent
sys.path.insert(0, str(TRAINING))

from l2v_training import data as datamod  # noqa: E402


@pytest.fixture(scope="session")
def data_dir():
    d = datamod.data_dir()
    if not (d / "carmen-corrected").is_dir():
        pytest.skip(f"real data not found at {d} (set L2V_DATA_DIR to the shared/data folder)")
    return d

import os
from pathlib import Path

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[1]
DIAGRAMS = sorted((ROOT / "diagrams").glob("*.yaml"))


@pytest.fixture
def rng():
    import numpy as np

    return np.random.default_rng(12345)

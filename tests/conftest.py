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


SERIAL_MODULES = {"test_data_safety", "test_live", "test_montecarlo", "test_results_folder",
                  "test_robot_interface"}
"""Modules whose long tests run processes against the wall clock (real-time pacing,
kills at random instants, timeouts, Dask workers): their ``slow`` tests are also marked
``serial``, and CI runs them one at a time after the other long tests, which it spreads
over the cores (``.ci/run``)."""


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("slow") and item.module.__name__ in SERIAL_MODULES:
            item.add_marker(pytest.mark.serial)

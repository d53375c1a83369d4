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


SERIAL_MODULES = {"test_live", "test_robot_interface"}
"""Modules whose long tests pace processes by the wall clock (the live run and the LCM
station and controller, real time with timeouts of a few periods): their ``slow`` tests
are also marked ``serial``, and CI runs them one at a time after the other long tests,
which it spreads over the cores (``.ci/run``).  The kill-and-resume, results-folder and
Dask tests kill processes at instants they observe (a line printed, a child process
seen) and wait with timeouts of 30 s or more, so they run with the spread ones: a loaded
machine makes them slower, not wrong."""


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("slow") and item.module.__name__ in SERIAL_MODULES:
            item.add_marker(pytest.mark.serial)

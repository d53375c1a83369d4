"""The run processes of the Dask runner (apc_drake.studies.runner.RunProcess): runs go
to a child process that is replaced after ``recycle_after`` runs, so the memory Drake
1.51 leaks per closed-loop run dies with the child."""

import gc
import os

import pytest

from apc_drake.studies.runner import DaskRunner, RunFailedInChild, RunProcess


def _pid(_):
    return os.getpid()


def _raise(message):
    raise ValueError(message)


def _die(code):
    os._exit(code)


def _live_systems(scenario_yaml):
    """Build the closed loop once in this process; return how many Drake systems are
    alive here afterwards (on Drake 1.51 every diagram built stays alive)."""
    from pydrake.systems.framework import System

    from apc_drake.config import load_scenario
    from apc_drake.scenarios.build import build_closed_loop

    loop = build_closed_loop(load_scenario(data=scenario_yaml), log_signals=False)
    del loop
    gc.collect()
    return sum(isinstance(o, System) for o in gc.get_objects())


def test_runs_go_to_a_child_that_is_replaced_after_recycle_after_runs():
    runner = RunProcess(recycle_after=3)
    try:
        pids = [runner.call(_pid, None) for _ in range(7)]
    finally:
        runner.close()
    assert os.getpid() not in pids
    assert len(set(pids[0:3])) == len(set(pids[3:6])) == 1
    assert len({pids[0], pids[3], pids[6]}) == 3


def test_an_exception_comes_back_whole_and_a_dead_child_fails_only_its_run():
    runner = RunProcess(recycle_after=10)
    try:
        with pytest.raises(ValueError, match="bad input 7"):
            runner.call(_raise, "bad input 7")
        first = runner.call(_pid, None)
        with pytest.raises(RunFailedInChild, match="exit code 3"):
            runner.call(_die, 3)
        second = runner.call(_pid, None)       # a new child takes over
    finally:
        runner.close()
    assert first != second


def test_what_a_closed_loop_leaks_dies_with_its_run_process():
    from apc_drake.config import dump_scenario, load_scenario

    text = dump_scenario(load_scenario("diagrams/free_flight_pulse.yaml"))
    runner = RunProcess(recycle_after=2)
    try:
        counts = [runner.call(_live_systems, text) for _ in range(3)]
    finally:
        runner.close()
    # the third build is the first in a fresh process: it sees one diagram, whatever
    # the earlier ones left behind in theirs
    assert counts[2] == counts[0]
    assert counts[1] >= counts[0]


def test_dask_runner_maps_through_run_processes_and_can_run_in_the_worker():
    for recycle_after, in_worker in ((2, False), (0, True)):
        results = {}
        with DaskRunner(jobs=1, progress=False, recycle_after=recycle_after) as runner:
            worker_pid = list(runner.client.run(os.getpid).values())[0]
            failures = runner.map(_pid, range(5), results.__setitem__)
        assert failures == 0 and sorted(results) == list(range(5))
        pids = set(results.values())
        if in_worker:
            assert pids == {worker_pid}
        else:
            assert worker_pid not in pids and len(pids) == 3


def test_recycle_after_must_not_be_negative():
    with pytest.raises(ValueError, match="recycle_after"):
        DaskRunner(jobs=1, recycle_after=-1)

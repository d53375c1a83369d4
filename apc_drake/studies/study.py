"""The study loop that ``apc sweep``, ``apc grid`` and ``apc montecarlo`` configure.

A study is a list of named runs (:class:`RunItem`: its folder in the study folder, the
resolved scenario it runs, the task a worker gets) and what to write from their results
(:class:`Study`).  :func:`run_study`

1. claims the study folder (:func:`apc_drake.io.study_folder`: the folder's manifest and
   its ``.lock``, so a second study into it is refused and nothing apc did not write is
   touched), with the container subfolder of its runs if it has one;
2. resumes: a run whose folder is complete and holds the same resolved scenario
   (:func:`apc_drake.scenarios.run.stored_metrics`) is not run again;
3. submits the rest to :class:`apc_drake.studies.runner.DaskRunner` and writes each
   result, as it arrives, as a whole results folder
   (:func:`apc_drake.scenarios.run.store_files`: old folder or new, never a mix);
4. writes the summary from every result it has, also when SIGINT or SIGTERM stopped it
   (then it raises :class:`apc_drake.studies.runner.RunsInterrupted` after the summary),
   and the study folder's ``COMPLETE`` marker once every run is there (a study that
   still misses a run has no marker).

The callers build the item list before anything is written, so every run's scenario is
valid before the folder is claimed.
"""

from __future__ import annotations

import dataclasses as dc
import json
import sys
import time
from pathlib import Path
from typing import Callable

from apc_drake import io as aio
from apc_drake.scenarios.run import store_files, stored_metrics
from apc_drake.studies.runner import RECYCLE_AFTER, DaskRunner, RunsInterrupted

__all__ = ["RunItem", "Study", "Outcome", "run_study"]


@dc.dataclass(frozen=True)
class RunItem:
    """One run of a study.

    ``key``: how the study finds the run's result in :attr:`Outcome.results` (hashable);
    ``folder``: its results folder's name (in the study's container, if it has one);
    ``scenario_yaml``: its resolved scenario, which a stored folder must hold to be kept;
    ``task``: what the study's ``run`` function gets on a worker (picklable: YAML text,
    not Drake config objects); ``manifest``: what its folder's manifest records;
    ``title``: how progress lines name it (default: the folder)."""

    key: object
    folder: str
    scenario_yaml: str
    task: object
    manifest: dict = dc.field(default_factory=dict)
    title: str = ""

    @property
    def label(self) -> str:
        return self.title or self.folder


@dc.dataclass
class Outcome:
    """What a study has: ``results`` {key: metrics as read back from metrics.json} in
    item order, ``failed`` {key: message}, the signal that ``interrupted`` it (or None),
    the ``wall`` time of its runs (s) and the number of Dask ``workers`` (None when
    nothing ran)."""

    items: list
    results: dict
    failed: dict
    interrupted: str | None
    wall: float
    workers: int | None

    @property
    def missing(self) -> list:
        """The items without a result (failed, not run, or interrupted)."""
        return [it for it in self.items if it.key not in self.results]


@dc.dataclass(frozen=True)
class Study:
    """How a kind of study uses the loop.

    ``kind``: the study folder's kind and the progress label; ``run``: on a worker,
    ``run(task) -> (metrics, {file name: bytes})`` of one run's folder (a module-level
    function: it travels by reference); ``summary(outcome)``: writes the summary files
    (also for a partial study); ``container``: the subfolder that holds the runs (None:
    the study folder itself); ``base_yaml``: the base scenario, written as the study's
    ``scenario.yaml`` (None: not written); ``noun``: what progress lines call a run;
    ``lock_runs``: each run folder also takes its own lock beside it (as ``apc run``
    does), not only the study's; ``complete_info(outcome)``: the content of the study's
    ``COMPLETE`` marker, written once every run is there (None: the study has no
    marker); ``describe(metrics)``: a few words printed when a run arrives (None:
    the progress line alone)."""

    kind: str
    run: Callable
    summary: Callable
    container: str | None = None
    base_yaml: str | None = None
    noun: str = "runs"
    lock_runs: bool = False
    complete_info: Callable | None = None
    describe: Callable | None = None


class _Timed:
    """On a worker: ``run(task)`` of a numbered ``(i, task)``, as ``(metrics, files,
    wall s)`` with the metrics as they read back from ``metrics.json`` (NaN as None),
    like a resumed run's."""

    def __init__(self, run):
        self.run = run

    def __call__(self, numbered):
        _, task = numbered
        t0 = time.perf_counter()
        metrics, files = self.run(task)
        if "metrics.json" in files:
            metrics = json.loads(files["metrics.json"])
        return metrics, files, time.perf_counter() - t0


def run_study(study: Study, items: list[RunItem], out_dir, jobs: int = 2,
              scheduler: str | None = None, progress: bool = True,
              recycle_after: int = RECYCLE_AFTER) -> Outcome:
    """Run ``items`` as ``study`` into the study folder ``out_dir`` (see the module
    docstring); returns the :class:`Outcome`.  ``jobs`` local Dask workers (at most one
    per run to do) or the cluster at ``scheduler``; ``recycle_after``: see
    :class:`apc_drake.studies.runner.DaskRunner`."""
    items = list(items)
    if len(items) != len({it.key for it in items}) or len(items) != len({it.folder
                                                                        for it in items}):
        raise ValueError(f"{study.kind}: two runs share a key or a folder")
    with aio.study_folder(out_dir, study.kind, study.container) as out_dir:
        runs = Path(out_dir) / study.container if study.container else Path(out_dir)
        results, failed, todo = {}, {}, []
        for it in items:
            metrics = stored_metrics(runs / it.folder, it.scenario_yaml)
            if metrics is not None:
                results[it.key] = metrics
            else:
                todo.append(it)
        if todo:                                    # no longer a complete study
            (out_dir / aio.COMPLETE_MARKER).unlink(missing_ok=True)
        if progress and results:
            print(f"[{study.kind}] {len(results)} of {len(items)} {study.noun} already "
                  f"complete in {out_dir}; running the other {len(todo)}",
                  file=sys.stderr, flush=True)
        if study.base_yaml is not None:
            aio.write_text(out_dir / "scenario.yaml", study.base_yaml)

        def on_result(numbered, value):
            item = todo[numbered[0]]
            metrics, files, wall = value
            store_files(runs / item.folder, files, item.manifest, lock=study.lock_runs)
            results[item.key] = metrics
            if progress and study.describe is not None:
                print(f"[{study.kind}] {item.label}: {study.describe(metrics)} in "
                      f"{wall:.0f} s", file=sys.stderr, flush=True)

        def on_failure(numbered, message):
            item = todo[numbered[0]]
            failed[item.key] = message
            if progress:
                print(f"[{study.kind}] {item.label}: FAILED: {message}", file=sys.stderr,
                      flush=True)

        t0 = time.perf_counter()
        interrupted = workers = None
        if todo:
            try:
                with DaskRunner(jobs=min(jobs, len(todo)), scheduler=scheduler,
                                progress=progress, label=study.kind,
                                recycle_after=recycle_after) as runner:
                    workers = runner.workers()
                    runner.map(_Timed(study.run), list(enumerate(it.task for it in todo)),
                               on_result, on_failure)
            except RunsInterrupted as exc:
                interrupted = exc.signal_name
        outcome = Outcome(items=items,
                          results={it.key: results[it.key] for it in items
                                   if it.key in results},
                          failed=failed, interrupted=interrupted,
                          wall=time.perf_counter() - t0, workers=workers)
        study.summary(outcome)
        if interrupted:
            raise RunsInterrupted(interrupted)
        if study.complete_info is not None and not outcome.missing:
            aio.write_json(out_dir / aio.COMPLETE_MARKER, study.complete_info(outcome))
        return outcome

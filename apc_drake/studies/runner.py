"""Many runs on Dask: an embedded ``distributed.LocalCluster`` or an existing cluster.

:class:`DaskRunner` is what ``apc sweep`` and ``apc montecarlo`` run on.  By default it
starts a ``LocalCluster`` of ``jobs`` worker processes with one thread each (Dask's
nannies already set ``OMP_NUM_THREADS=1`` and the like before a worker starts); with
``scheduler="tcp://HOST:PORT"`` the same tasks go to an existing Dask cluster, whose
workers need this package installed (no shared file system: workers return what a run
produced and the client writes it).

* A worker that dies mid-run has its run rescheduled by Dask (up to
  ``distributed.scheduler.allowed-failures`` times); a run that raises is reported as
  failed and the others go on.
* Run processes: on Drake 1.51 a closed-loop run leaks about 9 MB of C++ memory in
  the process that ran it (Python ``LeafSystem``s kept alive through C++; see the
  README).  So each worker runs its tasks in a child process (:class:`RunProcess`) that
  is replaced by a fresh one after ``recycle_after`` runs (default
  :data:`RECYCLE_AFTER`; 0 runs them in the worker itself).  The worker stays small and
  the child's memory is bounded; a child that crashes in native code fails its run
  (:class:`RunFailedInChild`) and the next run gets a new child.  Embedded workers have
  no memory limit: Dask's would pause or kill a worker mid-study.
* Results are handed to a callback as they arrive (so the client keeps none of them).
* SIGINT or SIGTERM cancels what is queued, closes the embedded cluster (its worker
  processes end) and raises :class:`RunsInterrupted`.  The embedded cluster's worker
  processes also die with the client, even when it is killed (``PR_SET_PDEATHSIG`` on
  Linux; a LocalCluster's nannies live in the client process itself).
* A progress line (a bar on a terminal) says how many runs are done.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import logging
import os
import pickle
import signal
import struct
import sys
import time

__all__ = ["DaskRunner", "RunsInterrupted", "RunFailedInChild", "RunProcess",
           "RECYCLE_AFTER"]

#: Runs after which a worker's run process is replaced by a fresh one (about 9 MB leak
#: per run on Drake 1.51: 50 runs is about 0.5 GB; a new process costs a few seconds).
RECYCLE_AFTER = 50



class RunsInterrupted(KeyboardInterrupt):
    """The runs were stopped by SIGINT or SIGTERM (``signal_name``)."""

    def __init__(self, signal_name: str):
        super().__init__(signal_name)
        self.signal_name = signal_name


def _die_with_parent() -> None:
    """Linux: this process gets SIGKILL when its parent dies."""
    if not sys.platform.startswith("linux"):
        return
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)                  # PR_SET_PDEATHSIG
    if os.getppid() == 1:                              # the parent is already gone
        os._exit(1)


def _plugins():
    from distributed.diagnostics.plugin import WorkerPlugin

    class WorkerSetup(WorkerPlugin):
        """Each worker process of the embedded cluster dies with the client (its parent:
        the nannies of a LocalCluster live in the client process), and limits its
        thread pools."""

        name = "apc-worker-setup"

        def setup(self, worker):
            from apc_drake import threads

            _die_with_parent()
            threads.configure_environment()

    return (WorkerSetup(),)


class RunFailedInChild(RuntimeError):
    """A run's process ended without an answer (a crash in native code, a kill)."""


def _send(fd: int, obj) -> None:
    import cloudpickle       # Dask's own pickler: functions defined in __main__ travel too

    data = cloudpickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    view = memoryview(struct.pack("<Q", len(data)) + data)
    while view:
        view = view[os.write(fd, view):]


def _receive(fd: int, load: bool = True):
    """The next object from ``fd`` (its pickled bytes with ``load=False``); None at end
    of file."""
    def exactly(n):
        chunks, left = [], n
        while left:
            chunk = os.read(fd, min(left, 1 << 20))
            if not chunk:
                return None
            chunks.append(chunk)
            left -= len(chunk)
        return b"".join(chunks)

    head = exactly(8)
    if head is None:
        return None
    data = exactly(struct.unpack("<Q", head)[0])
    if data is None or not load:
        return data
    return pickle.loads(data)


def _child_main(task_fd: int, answer_fd: int) -> None:
    """The run process (``python -m apc_drake.studies.runner TASK_FD ANSWER_FD``): runs
    pickled ``(fn, item)`` tasks one after the other and answers ``("ok", value)`` or
    ``("error", exception, traceback text)``.  Exits at end of input, or as soon as its
    parent (the Dask worker) is gone."""
    import threading
    import traceback

    signal.signal(signal.SIGINT, signal.SIG_IGN)   # the parent decides; it may be killed
    parent = os.getppid()

    def watch_parent():
        while True:
            if os.getppid() != parent:
                os._exit(1)
            time.sleep(0.5)

    threading.Thread(target=watch_parent, daemon=True).start()
    while True:
        task = _receive(task_fd, load=False)
        if task is None:
            return
        try:
            fn, item = pickle.loads(task)
            answer = ("ok", fn(item))
        except BaseException as exc:                    # noqa: BLE001 - sent back whole
            text = traceback.format_exc()
            try:
                pickle.dumps(exc)
            except Exception:                           # noqa: BLE001
                exc = RuntimeError(f"{type(exc).__name__}: {exc}")
            answer = ("error", exc, text)
        _send(answer_fd, answer)


class RunProcess:
    """A child Python process that runs tasks for this (worker) process and is replaced
    by a fresh one after ``recycle_after`` runs, so what a run leaks dies with its child.
    Uses ``subprocess`` and two pipes (not ``multiprocessing``: Dask workers are daemonic
    processes and may not have multiprocessing children)."""

    def __init__(self, recycle_after: int):
        self.recycle_after, self.proc, self.runs = recycle_after, None, 0

    def _start(self) -> None:
        import subprocess

        task_r, self._task_w = os.pipe()
        self._answer_r, answer_w = os.pipe()
        # the child imports what this process can import (a task's function is pickled
        # by reference to its module)
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "apc_drake.studies.runner", str(task_r), str(answer_w)],
            pass_fds=(task_r, answer_w), stdin=subprocess.DEVNULL, env=env)
        os.close(task_r)
        os.close(answer_w)
        self.runs = 0

    def close(self) -> None:
        """End the child (it exits at end of input) and wait for it."""
        if self.proc is None:
            return
        with contextlib.suppress(OSError):
            os.close(self._task_w)
        try:
            self.proc.wait(timeout=30)
        except Exception:                               # noqa: BLE001
            self.proc.kill()
            self.proc.wait()
        with contextlib.suppress(OSError):
            os.close(self._answer_r)
        self.proc = None

    def call(self, fn, item):
        """``fn(item)`` in the child; its exception is raised here."""
        if self.proc is None or self.proc.poll() is not None:
            self.close()
            self._start()
        try:
            _send(self._task_w, (fn, item))
            answer = _receive(self._answer_r)
        except BrokenPipeError:
            answer = None
        if answer is None:
            code = self.proc.wait()
            self.proc = None
            raise RunFailedInChild(f"the run's process ended with exit code {code} "
                                   "before answering")
        self.runs += 1
        if self.runs >= self.recycle_after:
            self.close()
        if answer[0] == "error":
            raise answer[1]
        return answer[1]


_run_process: RunProcess | None = None


class RecyclingTask:
    """``fn`` as a Dask task: with ``recycle_after`` > 0 it runs in this worker's
    :class:`RunProcess` (a fresh one every ``recycle_after`` runs), with 0 in the worker
    itself; see the module docstring."""

    def __init__(self, fn, recycle_after: int):
        self.fn, self.recycle_after = fn, recycle_after

    def __call__(self, item):
        global _run_process
        if not self.recycle_after:
            return self.fn(item)
        if _run_process is None or _run_process.recycle_after != self.recycle_after:
            if _run_process is not None:
                _run_process.close()
            _run_process = RunProcess(self.recycle_after)
            import atexit

            atexit.register(_run_process.close)
        return _run_process.call(self.fn, item)


class DaskRunner:
    """``with DaskRunner(jobs=2) as runner: runner.map(fn, items, on_result)``; see the
    module docstring.  ``scheduler``: address of an existing Dask scheduler (then
    ``jobs`` is ignored).  ``recycle_after``: runs after which a worker process is
    replaced (0: never; see the module docstring)."""

    def __init__(self, jobs: int = 2, scheduler: str | None = None, progress: bool = True,
                 label: str = "runs", recycle_after: int = RECYCLE_AFTER):
        if scheduler is None and jobs < 1:
            raise ValueError(f"jobs must be >= 1, got {jobs}")
        if recycle_after < 0:
            raise ValueError(f"recycle_after must be >= 0 (0: never), got {recycle_after}")
        self.jobs, self.scheduler, self.progress, self.label = jobs, scheduler, progress, label
        self.recycle_after = recycle_after
        self.cluster = self.client = None

    def __enter__(self) -> "DaskRunner":
        from distributed import Client, LocalCluster

        if self.scheduler:
            self.client = Client(self.scheduler, timeout="20s")
        else:
            # Each run leaks about 9 MB of C++ objects in its worker on Drake 1.51 (see
            # the README).  Recycling the workers (RecyclingTask) bounds that; Dask's
            # memory limit would instead pause a worker at 80 % of its share and stall
            # the study, or kill and restart it mid-run.  So no memory limit.
            # The scheduler's HTTP server always runs (dashboard_address=None does not
            # stop it in distributed 2026.11): a free local port, so that two studies at
            # once do not clash on 8787.
            self.cluster = LocalCluster(n_workers=self.jobs, threads_per_worker=1,
                                        processes=True, dashboard_address="127.0.0.1:0",
                                        silence_logs=logging.ERROR, memory_limit=0)
            self.client = Client(self.cluster)
            for plugin in _plugins():
                self.client.register_plugin(plugin)
        return self

    def workers(self) -> int:
        """How many workers the cluster has now."""
        return len(self.client.scheduler_info().get("workers", {}))

    def __exit__(self, exc_type, exc, tb):
        with contextlib.suppress(Exception):
            self.client.close(timeout=10)
        if self.cluster is not None:
            with contextlib.suppress(Exception):
                self.cluster.close(timeout=20)
        return False

    def map(self, fn, items, on_result, on_failure=None) -> int:
        """Run ``fn(item)`` for every item; ``on_result(item, value)`` in the client as
        each finishes, ``on_failure(item, message)`` for one that raised.  Returns the
        number of failures.  Raises :class:`RunsInterrupted` on SIGINT or SIGTERM after
        cancelling the rest."""
        from distributed import as_completed

        items = list(items)
        if not items:
            return 0
        # both signals get their own handler while the runs go on: a process started in
        # the background by a shell without job control (`cmd &` in a script) inherits
        # SIGINT ignored, and Python then installs no KeyboardInterrupt handler, so a
        # `kill -INT` would be let through and the study run to its end
        previous = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}

        def on_signal(signum, frame):
            raise RunsInterrupted(signal.Signals(signum).name)

        for sig in previous:
            signal.signal(sig, on_signal)
        futures = {}
        failures = done = 0
        t0 = time.perf_counter()
        task = RecyclingTask(fn, self.recycle_after)
        try:
            for item in items:
                futures[self.client.submit(task, item, pure=False)] = item
            for future in as_completed(futures):
                item = futures.pop(future)
                done += 1
                if future.status == "error":
                    failures += 1
                    exc = future.exception()
                    if on_failure is not None:
                        on_failure(item, f"{type(exc).__name__}: {exc}")
                else:
                    on_result(item, future.result())
                future.release()
                self._report(done, len(items), failures, t0)
        except KeyboardInterrupt as exc:
            name = exc.signal_name if isinstance(exc, RunsInterrupted) else "SIGINT"
            with contextlib.suppress(Exception):
                self.client.cancel(list(futures), force=True)
            raise RunsInterrupted(name) from None
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler if handler is not None else signal.SIG_DFL)
            if self.progress and sys.stderr.isatty():
                print(file=sys.stderr)
        return failures

    def _report(self, done: int, total: int, failures: int, t0: float) -> None:
        if not self.progress:
            return
        elapsed = time.perf_counter() - t0
        eta = elapsed / done * (total - done)
        width = 30
        bar = "#" * int(width * done / total) + "." * (width - int(width * done / total))
        text = (f"[{self.label}] [{bar}] {done}/{total} runs done"
                f"{f', {failures} failed' if failures else ''}, {elapsed:.0f} s elapsed, "
                f"about {eta:.0f} s left")
        if sys.stderr.isatty():
            print("\r" + text, end="", file=sys.stderr, flush=True)
        elif done == total or done % max(1, total // 20) == 0 or total <= 20:
            print(text, file=sys.stderr, flush=True)


if __name__ == "__main__":
    _child_main(int(sys.argv[1]), int(sys.argv[2]))

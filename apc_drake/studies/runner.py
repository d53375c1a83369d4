"""Many runs on Dask: an embedded ``distributed.LocalCluster`` or an existing cluster.

:class:`DaskRunner` is what ``apc sweep`` and ``apc montecarlo`` run on.  By default it
starts a ``LocalCluster`` of ``jobs`` worker processes with one thread each (Dask's
nannies already set ``OMP_NUM_THREADS=1`` and the like before a worker starts); with
``scheduler="tcp://HOST:PORT"`` the same tasks go to an existing Dask cluster, whose
workers need this package installed (no shared file system: workers return what a run
produced and the client writes it).

* A worker that dies mid-run has its run rescheduled by Dask (up to
  ``distributed.scheduler.allowed-failures`` times); a run that raises is reported as
  failed and the others go on.  Embedded workers have no memory limit (a run leaks
  about 9 MB of C++ memory in its worker; see the README).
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
import signal
import sys
import time

__all__ = ["DaskRunner", "RunsInterrupted"]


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


class DaskRunner:
    """``with DaskRunner(jobs=2) as runner: runner.map(fn, items, on_result)``; see the
    module docstring.  ``scheduler``: address of an existing Dask scheduler (then
    ``jobs`` is ignored)."""

    def __init__(self, jobs: int = 2, scheduler: str | None = None, progress: bool = True,
                 label: str = "runs"):
        if scheduler is None and jobs < 1:
            raise ValueError(f"jobs must be >= 1, got {jobs}")
        self.jobs, self.scheduler, self.progress, self.label = jobs, scheduler, progress, label
        self.cluster = self.client = None

    def __enter__(self) -> "DaskRunner":
        from distributed import Client, LocalCluster

        if self.scheduler:
            self.client = Client(self.scheduler, timeout="20s")
        else:
            # Each run leaks about 9 MB of C++ objects in the worker (see the README).
            # Dask's default memory limit would pause a worker once the leak reaches 80 %
            # of its share of the machine, and the study would stall (seen at 9.4 GiB);
            # restarting workers at a limit sent SIGTERM to this process in our tries.
            # So the embedded workers have no memory limit.
            self.cluster = LocalCluster(n_workers=self.jobs, threads_per_worker=1,
                                        processes=True, dashboard_address=None,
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
        previous = signal.getsignal(signal.SIGTERM)

        def on_term(signum, frame):
            raise RunsInterrupted("SIGTERM")

        signal.signal(signal.SIGTERM, on_term)
        futures = {}
        failures = done = 0
        t0 = time.perf_counter()
        try:
            for item in items:
                futures[self.client.submit(fn, item, pure=False)] = item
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
            signal.signal(signal.SIGTERM, previous)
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

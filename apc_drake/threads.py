"""Thread settings: one thread per process for BLAS, OpenMP and numba.

The control loop runs small dense linear algebra (90x90 factorizations, 28x28 blocks)
at 250 Hz; multi-threaded BLAS only adds synchronization there, and with several
processes (sweeps, Monte Carlo) it oversubscribes the cores (measured under load: an RTI
median of 7.0 ms with the default threads against 1.45 ms with one).  So:

* the ``apc`` command and every sweep worker call :func:`configure_environment` before
  NumPy, SciPy or numba are imported (environment variables ``OMP_NUM_THREADS``,
  ``OPENBLAS_NUM_THREADS``, ``MKL_NUM_THREADS``, ``NUMBA_NUM_THREADS``, ...);
* :func:`apc_drake.scenarios.run.run` also limits the already-loaded thread pools for the
  duration of a run (:func:`limited`, threadpoolctl), and restores them afterwards, so a
  notebook that imported NumPy first gets the same behaviour without being changed for
  good.

Override with the environment variable ``APC_DRAKE_THREADS`` (a positive integer), for
example ``APC_DRAKE_THREADS=4 apc run ...``.

A first run compiles its numba kernels (numba's on-disk cache cold): the QP solver's,
which take the longest, compile in a helper process (:func:`start_warm_ups`, started by
``apc run`` before Drake is imported and by :func:`apc_drake.scenarios.run.warm_up`)
while the run's own process compiles the others; the run then loads them from the cache.
"""

from __future__ import annotations

import atexit
import contextlib
import importlib
import os
import subprocess
import sys

ENV_VAR = "APC_DRAKE_THREADS"
_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
              "BLIS_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS",
              "NUMBA_NUM_THREADS")


def thread_count() -> int:
    """Threads per process: ``$APC_DRAKE_THREADS`` if set (a positive integer), else 1."""
    text = os.environ.get(ENV_VAR, "").strip()
    if not text:
        return 1
    try:
        n = int(text)
    except ValueError:
        raise ValueError(f"{ENV_VAR}: must be a positive integer, got {text!r}") from None
    if n < 1:
        raise ValueError(f"{ENV_VAR}: must be a positive integer, got {text!r}")
    return n


def configure_environment() -> int:
    """Set the thread-count variables for this process and its children (before the
    numerical libraries start).  Returns the count."""
    n = thread_count()
    for name in _VARIABLES:
        os.environ[name] = str(n)
    return n


@contextlib.contextmanager
def limited():
    """Limit the loaded BLAS / OpenMP pools (threadpoolctl) and numba to
    :func:`thread_count` threads inside the ``with`` block."""
    from threadpoolctl import threadpool_limits
    import numba

    n = thread_count()
    previous = numba.get_num_threads()
    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    try:
        with threadpool_limits(limits=n):
            yield n
    finally:
        numba.set_num_threads(previous)


WARM_UPS = ("apc_drake.nmpc.qp",)
"""Modules whose ``warm_up()`` a first run runs in a helper process: the QP solver's
kernels take the longest to compile and depend on no other kernel (numba's cache is
shared through its folder, so the run's process then loads them)."""
_helpers: dict = {}


def cache_is_cold(module) -> bool:
    """True when numba's on-disk cache has no machine code for some compiled kernel of
    ``module`` or of the ``apc_drake`` modules it imports as names (``qp`` ->
    ``active_set``), read from their cache indexes (milliseconds).  False when it cannot
    tell (caching off, a numba whose internals differ)."""
    import types

    import numba

    modules = [module] + [m for m in vars(module).values() if isinstance(m, types.ModuleType)
                          and m.__name__.startswith("apc_drake.")]
    try:
        return any(not obj._cache._cache_file._load_index()
                   for m in modules for obj in vars(m).values()
                   if isinstance(obj, numba.core.registry.CPUDispatcher)
                   and obj.__module__ == m.__name__)
    except Exception:               # noqa: BLE001 (only a heuristic)
        return False


def start_warm_ups(modules=WARM_UPS) -> None:
    """Start one helper process per module of ``modules`` whose numba cache is cold
    (:func:`cache_is_cold`), running its ``warm_up()``; none on a one-core machine, none
    for a module that already has one.  A helper that fails costs only time: the
    warm-up that follows compiles whatever is still missing."""
    if (os.cpu_count() or 1) < 2:
        return
    for name in modules:
        if name in _helpers:
            continue
        try:
            if not cache_is_cold(importlib.import_module(name)):
                continue
            code = f"from apc_drake import threads; threads.configure_environment(); " \
                   f"import {name} as m; m.warm_up()"
            _helpers[name] = subprocess.Popen(
                [sys.executable, "-c", code], stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        except Exception:           # noqa: BLE001 (the run compiles it itself)
            continue


def join_warm_ups(timeout: float = 900.0) -> None:
    """Wait for the helpers of :func:`start_warm_ups` (at most ``timeout`` s each)."""
    for proc in _helpers.values():
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            pass


@atexit.register
def stop_warm_ups() -> None:
    """End the helpers still running (interrupted, failed or hung: none outlives the
    process that started it), and forget them."""
    for proc in _helpers.values():
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    _helpers.clear()

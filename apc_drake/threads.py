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
"""

from __future__ import annotations

import contextlib
import os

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

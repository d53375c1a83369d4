"""A fresh clone's first ``apc run``: wall time to the first simulated step and in all,
CPU time (user + sys, this process's children), from empty caches.

    python benchmarks/bench_first_run.py [diagrams/free_flight_pulse.yaml] [--warm] [--compiled]

Runs ``apc run SCENARIO --out TMP`` in a child process with ``APC_DRAKE_CACHE`` and
``NUMBA_CACHE_DIR`` pointing to empty folders (``--warm``: the same folders again, after
a first run filled them; ``--compiled``: the README's set-up order instead, ``apc
compile SCENARIO`` timed first in the empty folders, then the first ``apc run``).  The child marks the moment the simulator starts (the run's
``threads.limited()`` block, entered right before ``Simulator.Initialize``) on stderr.
The numbers depend on the machine's load: the load averages are printed with them, and
the CPU time (which includes the compile helper's, apc_drake.threads.start_warm_ups) is
the less sensitive number.  The child runs in this repository's folder, so it imports
this checkout's ``apc_drake`` (the current directory comes first on ``sys.path``).
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import sys, time
t0 = float(sys.argv[1])
from apc_drake import threads
_limited = threads.limited
def limited():
    print(f"@@first-step {time.time() - t0:.2f}", file=sys.stderr, flush=True)
    return _limited()
threads.limited = limited
from apc_drake.cli import main
sys.exit(main(sys.argv[2:]))
"""


def measure(scenario: Path, cache: Path, extra=()) -> dict:
    env = dict(os.environ, APC_DRAKE_CACHE=str(cache / "apc"),
               NUMBA_CACHE_DIR=str(cache / "numba"))
    load = os.getloadavg()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    with tempfile.TemporaryDirectory() as out:
        t0 = time.time()
        proc = subprocess.run([sys.executable, "-c", CHILD, repr(t0), "run", str(scenario),
                               "--out", out, *extra], env=env, capture_output=True,
                              text=True, cwd=ROOT)
        total = time.time() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout + proc.stderr)
        raise SystemExit(f"apc run failed ({proc.returncode})")
    first = [float(line.split()[1]) for line in proc.stderr.splitlines()
             if line.startswith("@@first-step")]
    metrics = {}
    for line in proc.stdout.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0] in ("realtime_factor", "solve_ms_median"):
            metrics[parts[0]] = parts[1]
    return {"first_step_s": first[0] if first else None, "total_s": round(total, 1),
            "cpu_s": round(after.ru_utime + after.ru_stime - before.ru_utime
                           - before.ru_stime, 1),
            "load_before": tuple(round(v, 2) for v in load),
            "load_after": tuple(round(v, 2) for v in os.getloadavg()), **metrics,
            "stderr_tail": [l for l in proc.stderr.splitlines() if "compiled" in l]}


def compile_first(scenario: Path, cache: Path) -> dict:
    """``apc compile SCENARIO`` in the empty caches: its wall and CPU time."""
    env = dict(os.environ, APC_DRAKE_CACHE=str(cache / "apc"),
               NUMBA_CACHE_DIR=str(cache / "numba"))
    load = os.getloadavg()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.time()
    proc = subprocess.run([sys.executable, "-m", "apc_drake.cli", "compile", str(scenario)],
                          env=env, capture_output=True, text=True, cwd=ROOT)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout + proc.stderr)
        raise SystemExit(f"apc compile failed ({proc.returncode})")
    return {"compile_s": round(time.time() - t0, 1),
            "cpu_s": round(after.ru_utime + after.ru_stime - before.ru_utime
                           - before.ru_stime, 1),
            "load_before": tuple(round(v, 2) for v in load),
            "load_after": tuple(round(v, 2) for v in os.getloadavg())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", type=Path,
                        default=ROOT / "diagrams" / "free_flight_pulse.yaml")
    parser.add_argument("--warm", action="store_true",
                        help="also measure a second run with the caches the first filled")
    parser.add_argument("--compiled", action="store_true",
                        help="run `apc compile SCENARIO` first (the README's set-up order)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as cache:
        if args.compiled:
            print("apc compile", compile_first(args.scenario, Path(cache)), flush=True)
            print("first apc run after it", measure(args.scenario, Path(cache)), flush=True)
            return
        print("cold", measure(args.scenario, Path(cache)), flush=True)
        if args.warm:
            print("warm", measure(args.scenario, Path(cache)), flush=True)


if __name__ == "__main__":
    main()

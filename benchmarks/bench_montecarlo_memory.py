"""The Monte Carlo client's memory against the number of samples.

Runs ``apc montecarlo``'s code path (``run_montecarlo`` on an embedded LocalCluster, as
the command does) on ``diagrams/robustness.yaml`` shortened to very short runs, once per
N, and samples the client process's resident memory (``/proc/self/statm``) every 50 ms
while the study runs, and the largest resident memory of any of its child processes (the
Dask workers and their run processes, through ``psutil``).  Prints per N: runs, wall
time, client RSS before, peak RSS, peak minus before, the largest child RSS, and the
growth per 1000 runs between the smallest and the largest N.  Memory that stays flat
as N grows is what the streaming design and the recycled run processes promise.

    python benchmarks/bench_montecarlo_memory.py [--samples 100 1000] [--jobs 2]
"""

from apc_drake import threads

threads.configure_environment()

import argparse  # noqa: E402
import os  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from apc_drake.config import load_scenario  # noqa: E402
from apc_drake.studies.montecarlo import run_montecarlo  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SHORT = ("{simulation: {duration: 0.05}, estimation: perfect, "
         "external_force: {start: 0.01, end: 0.05}}")


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def largest_child_rss() -> int:
    import psutil       # comes with distributed

    largest = 0
    for child in psutil.Process().children(recursive=True):
        try:
            largest = max(largest, child.memory_info().rss)
        except psutil.Error:                    # ended meanwhile
            pass
    return largest


class PeakSampler(threading.Thread):
    def __init__(self, period=0.05):
        super().__init__(daemon=True)
        self.period, self.peak, self._halt = period, rss_bytes(), threading.Event()
        self.child_peak = 0

    def run(self):
        while not self._halt.is_set():
            self.peak = max(self.peak, rss_bytes())
            self.child_peak = max(self.child_peak, largest_child_rss())
            time.sleep(self.period)

    def stop(self):
        self._halt.set()
        self.join()
        return max(self.peak, rss_bytes())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, nargs="+", default=[100, 1000])
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    base = load_scenario(ROOT / "diagrams" / "robustness.yaml", overrides=[SHORT])
    rows = []
    for n in args.samples:
        with tempfile.TemporaryDirectory() as tmp:
            before = rss_bytes()
            sampler = PeakSampler()
            sampler.start()
            t0 = time.perf_counter()
            run_montecarlo(base, n, Path(tmp) / "mc", jobs=args.jobs, progress=False)
            wall = time.perf_counter() - t0
            peak = sampler.stop()
        rows.append((n, 2 * n, wall, before, peak))
        print(f"N = {n:5d}: {2 * n} runs in {wall:.0f} s; client RSS before "
              f"{before / 2**20:.0f} MiB, peak {peak / 2**20:.0f} MiB, "
              f"+{(peak - before) / 2**20:.1f} MiB; largest worker or run process "
              f"{sampler.child_peak / 2**20:.0f} MiB", flush=True)
    if len(rows) >= 2:
        (n0, r0, _, b0, p0), (n1, r1, _, b1, p1) = rows[0], rows[-1]
        growth = ((p1 - b1) - (p0 - b0)) / 2**20 / (r1 - r0) * 1000
        print(f"growth of the peak increase from N = {n0} to N = {n1}: "
              f"{growth:.2f} MiB per 1000 runs")


if __name__ == "__main__":
    main()

"""QP stage benchmark: the QPs whose hot start fails, solved with and without the
interior-point stage, side by side.

Records, from the saturated cell (the free-flight pulse with mbar = 0.1 m = 0.28 kg,
zeta = 1.5: the thrust bounds active for most of the pulse, the case where most steps
reach the QP's third stage) run in bench_rti's closed loop (NumPy plant), every PAC QP that the
unconstrained solution and the hot start did not solve, plus the three QPs recorded at
the wall push's first impact (``tests/data``).  Each is then solved by two
``MultipleShootingQpSolver`` objects, ``nmpc.qp_interior_iterations`` 0 (the
active-set method from the hot start alone) and the default, alternating QP by QP
(best of ``--repeats`` solves each, after one warm solve), so that machine noise hits
both alike.  Prints the median / p90 / p99 / max of the solve time (ms), the
active-set iterations, the ratios, and checks that both give the same solution.  Runs
as ``apc`` runs: one thread per process, the same warm-up.

    python benchmarks/bench_qp_stages.py [--seconds 6] [--repeats 3]
"""

from apc_drake import threads

threads.configure_environment()

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_rti  # noqa: E402

from apc_drake.config import load_scenario  # noqa: E402
from apc_drake.nmpc.qp import IPM_ITERATIONS, MultipleShootingQpSolver  # noqa: E402
from apc_drake.scenarios.run import warm_up  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SATURATED = ("{impedance: {mass: [], damping: [], stiffness: [], apparent_mass: 0.28, "
             "damping_ratio: 1.5}}")


def saturated_cell_qps(seconds: float) -> tuple[list, dict]:
    """The PAC QPs of ``seconds`` of the saturated cell that reached the third stage, as
    dicts of the multiple-shooting data with ``working`` (the hot start), and the
    solver's dimensions."""
    scenario = load_scenario(ROOT / "diagrams" / "free_flight_pulse.yaml",
                             overrides=[SATURATED])
    loop = bench_rti.ClosedLoop(scenario, True)
    solver = loop.ctl.solver
    qps = []

    def observe(q):
        if q["path"] not in ("unconstrained", "hot_start"):
            qps.append(dict(A=q["A"], B=q["B"], gap=q["gap"], e0=q["e0"], Cw=q["Cw"],
                            rw=q["rw"], U=q["U"], lo=np.r_[q["lo_t"], q["lo_u"]],
                            hi=np.r_[q["hi_t"], q["hi_u"]], working=q["working"]))
    solver.qp_observer = observe
    for k in range(int(seconds * scenario.nmpc.rate)):
        loop.step(k)
    qp = solver.qp
    dims = dict(N=qp.N, nx=qp.nx, nu=qp.nu, h=qp.h, g0=qp.g0, rho=qp.rho,
                exogenous=tuple(qp._si))
    return qps, dims


def wall_qps() -> list:
    qps = []
    for q in bench_rti.recorded_qps():
        qps.append(dict(A=q["A"], B=q["B"], gap=q["gap"], e0=q["e0"], Cw=q["Cw"],
                        rw=q["rw"], U=q["U"], lo=np.r_[q["lo_t"], q["lo_u"]],
                        hi=np.r_[q["hi_t"], q["hi_u"]], working=q["working"]))
    return qps


def side_by_side(qps, dims, repeats: int) -> dict:
    """Each QP solved by both solvers, alternating: {ipm: (times ms, iterations)}."""
    solvers = {ipm: MultipleShootingQpSolver(dims["N"], dims["nx"], dims["nu"], dims["h"],
                                             dims["g0"], dims["rho"],
                                             exogenous=dims["exogenous"], ipm_iterations=ipm)
               for ipm in (0, IPM_ITERATIONS)}
    out = {ipm: ([], []) for ipm in solvers}
    worst = 0.0
    for q in qps:
        args = (q["A"], q["B"], q["gap"], q["e0"], q["Cw"], q["rw"], q["U"], q["lo"],
                q["hi"], q["working"])
        sols = {}
        for ipm, s in solvers.items():
            s.solve_stacked(*args)
            best = np.inf
            for _ in range(repeats):
                t0 = time.perf_counter()
                sol = s.solve_stacked(*args)
                best = min(best, time.perf_counter() - t0)
            if not sol.status.ok:
                raise SystemExit(f"a QP was not solved (ipm {ipm}): {sol.status.name}")
            out[ipm][0].append(1e3 * best)
            out[ipm][1].append(sol.iterations)
            sols[ipm] = sol.du
        a, b = sols.values()
        worst = max(worst, float(np.abs(a - b).max() / max(np.abs(a).max(), 1e-12)))
    return {ipm: (np.array(t), np.array(i)) for ipm, (t, i) in out.items()}, worst


def table(title: str, res: dict) -> None:
    print(f"\n{title}")
    print("| interior-point stage | QPs | time median | p90 | p99 | max (ms) | "
          "active-set iterations median | max |")
    print("|---|---|---|---|---|---|---|---|")
    for ipm, (t, its) in res.items():
        label = "off (0)" if ipm == 0 else f"on ({ipm} iterations)"
        print(f"| {label} | {t.size} | {np.median(t):.3f} | {np.percentile(t, 90):.3f} | "
              f"{np.percentile(t, 99):.3f} | {t.max():.3f} | {np.median(its):.0f} | "
              f"{its.max()} |")
    (t0, _), (t1, _) = res.values()
    print(f"ratio on/off: median {np.median(t1) / np.median(t0):.2f}, p99 "
          f"{np.percentile(t1, 99) / np.percentile(t0, 99):.2f}, max {t1.max() / t0.max():.2f}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=6.0,
                        help="seconds of the saturated cell to record (default 6)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="timed solves per QP and solver, the best kept (default 3)")
    args = parser.parse_args()
    if args.seconds <= 0 or args.repeats < 1:
        parser.error("--seconds must be > 0 and --repeats >= 1")
    warm_up()
    t0 = time.perf_counter()
    qps, dims = saturated_cell_qps(args.seconds)
    print(f"recorded {len(qps)} QPs past the hot start in {args.seconds:g} s of the "
          f"saturated cell ({time.perf_counter() - t0:.0f} s)", flush=True)
    res, dev = side_by_side(qps, dims, args.repeats)
    table("Saturated cell (mbar = 0.1 m = 0.28 kg, zeta = 1.5), PAC QPs past the hot "
          "start", res)
    print(f"largest difference of the two solutions: {dev:.1e} relative")
    res, dev = side_by_side(wall_qps(), dims, args.repeats)     # PAC's QPs too
    table("Wall push: the three QPs recorded at the first impact, from their hot start", res)
    print(f"largest difference of the two solutions: {dev:.1e} relative")


if __name__ == "__main__":
    main()

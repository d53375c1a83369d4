"""Drake's OsqpSolver against a persistent OSQP workspace (the ``osqp`` package), on the
constrained QPs of a closed loop.

The QPs are recorded (``RtiSolver.qp_observer``) from the saturated cell of the sweep
(mbar = 0.1 m, zeta = 1.5, perfect information), where bounds are active on about a
fifth of the steps.  On each recorded constrained QP, both back-ends get the same data
the NMPC gives OSQP (``H = R'R``, ``g = R'(R^-T g)`` from the QR factor, the thrust and
rate bounds) and the same settings (``nmpc.qp_max_iter``, ``qp_eps_abs``,
``qp_eps_rel``, polishing off):

* ``drake``: ``OsqpSolver.Solve`` on the persistent ``MathematicalProgram``
  (``UpdateCoefficients``, ``set_bounds``), as :class:`apc_drake.nmpc.qp.CondensedQpSolver`
  runs it; Drake builds a new OSQP workspace on every call.
* ``osqp``: one ``osqp.OSQP`` workspace set up once, then per QP ``update(Px, q, l, u)``,
  a primal and dual warm start from the previous QP's solution, ``solve()``.

Prints the solve times (median, p90, max), iterations, and how far apart the two first
inputs ``du_0`` are, relative to the exact solution (the solver's verified result).
Needs the ``osqp`` package (``pip install osqp``; not a dependency of apc_drake).

    python benchmarks/bench_osqp_backends.py [--seconds 10]
"""

from apc_drake import threads

threads.configure_environment()

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import scipy.linalg  # noqa: E402
import scipy.sparse as sp  # noqa: E402

from apc_drake.config import ImpedanceConfig, load_scenario  # noqa: E402
from apc_drake.control.blocks import nmpc_systems  # noqa: E402
from apc_drake.scenarios import build  # noqa: E402
from apc_drake.scenarios.run import run, warm_up  # noqa: E402


def record_constrained_qps(seconds: float) -> tuple[list, object]:
    scenario = load_scenario("diagrams/free_flight_pulse.yaml", overrides=[
        f"{{estimation: perfect, simulation: {{duration: {seconds}}}, "
        f"external_force: {{start: 1.0, end: {seconds}}}}}"])
    scenario.impedance = ImpedanceConfig.from_design(0.1 * scenario.robot.mass, 2.0, 1.5)
    qps, solvers = [], []
    make = build.make_controller

    def observed(*args, **kwargs):
        controller = make(*args, **kwargs)
        solver = nmpc_systems(controller)[0].controller.solver
        solver.qp_observer = lambda q: qps.append(q) if q["status"] == 1 else None
        solvers.append(solver)
        return controller

    build.make_controller = observed
    try:
        run(scenario, progress=False, plots=False)
    finally:
        build.make_controller = make
    return qps, solvers[0]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args()
    try:
        import osqp
    except ImportError:
        raise SystemExit("this benchmark needs the osqp package: pip install osqp")
    warm_up()
    qps, solver = record_constrained_qps(args.seconds)
    qp = solver.qp
    n = qp.n
    cfg = solver.ocp.nmpc
    settings = {"max_iter": int(cfg.qp_max_iter), "eps_abs": float(cfg.qp_eps_abs),
                "eps_rel": float(cfg.qp_eps_rel)}
    print(f"{len(qps)} constrained QPs recorded; OSQP settings {settings}, polishing off")
    A = sp.csc_matrix(qp.A)
    triu = sp.triu(np.ones((n, n)), format="csc")
    work = osqp.OSQP()
    work.setup(P=triu, q=np.zeros(n), A=A, l=-np.ones(A.shape[0]), u=np.ones(A.shape[0]),
               polishing=False, verbose=False, **settings)
    rows, cols = triu.nonzero()
    order = np.lexsort((rows, cols))                      # CSC order of the upper triangle
    rows, cols = rows[order], cols[order]
    t_path = []
    t_drake, t_osqp, it_drake, it_osqp, gap_drake, gap_osqp = [], [], [], [], [], []
    x_prev = y_prev = None
    with threads.limited():
        for q in qps:
            R = scipy.linalg.qr(np.column_stack([q["M"], q["c"]]), mode="r")[0]
            Rn, gt = R[:n, :n], R[:n, n]
            H, g = Rn.T @ Rn, Rn.T @ gt
            lo = np.concatenate((q["lo_t"], q["lo_u"]))
            hi = np.concatenate((q["hi_t"], q["hi_u"]))
            exact = q["du"]
            scale = max(np.abs(exact[:6]).max(), 1e-6)
            # Drake, as CondensedQpSolver runs it
            t0 = time.perf_counter()
            qp._cost.evaluator().UpdateCoefficients(H, g, 0.0, is_convex=True)
            qp._thrust.evaluator().set_bounds(q["lo_t"], q["hi_t"])
            qp._rate.evaluator().set_bounds(q["lo_u"], q["hi_u"])
            result = qp.solver.Solve(qp.prog, qp._guess, qp.options)
            t_drake.append(1e3 * (time.perf_counter() - t0))
            it_drake.append(result.get_solver_details().iter)
            gap_drake.append(np.abs(result.GetSolution(qp.du)[:6] - exact[:6]).max() / scale)
            # the persistent workspace
            t0 = time.perf_counter()
            work.update(Px=H[rows, cols], q=g, l=lo, u=hi)
            if x_prev is not None:
                work.warm_start(x=x_prev, y=y_prev)
            res = work.solve()
            t_osqp.append(1e3 * (time.perf_counter() - t0))
            x_prev, y_prev = res.x, res.y
            it_osqp.append(res.info.iter)
            gap_osqp.append(np.abs(res.x[:6] - exact[:6]).max() / scale)
            # the whole constrained path of CondensedQpSolver (no hot start: OSQP, then
            # the verified refinement), for the share OSQP has in it
            t0 = time.perf_counter()
            qp.solve(q["M"], q["c"], q["lo_t"], q["hi_t"], q["lo_u"], q["hi_u"], (),
                     identity_tail=solver._sqrt_input_weight)
            t_path.append(1e3 * (time.perf_counter() - t0))

    def row(name, t, it, gap):
        print(f"{name:8s} solve ms median {np.median(t):.3f}  p90 {np.percentile(t, 90):.3f}  "
              f"max {np.max(t):.3f} | iterations median {np.median(it):.0f} | du_0 error "
              f"vs exact, median {100 * np.median(gap):.1f} %, p90 {100 * np.percentile(gap, 90):.1f} %")

    row("drake", t_drake, it_drake, gap_drake)
    row("osqp", t_osqp, it_osqp, gap_osqp)
    print(f"whole constrained QP path (Drake OSQP + refinement, no hot start): median "
          f"{np.median(t_path):.3f} ms, p90 {np.percentile(t_path, 90):.3f}, max {np.max(t_path):.3f}")
    print(f"ratio osqp / drake of the median solve time: {np.median(t_osqp) / np.median(t_drake):.2f}")


if __name__ == "__main__":
    main()

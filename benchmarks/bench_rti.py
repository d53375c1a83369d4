"""RTI solve-time benchmark: PAC and tracking NMPC over a realistic closed-loop sequence.

Hover, then the free-flight experiment's 4 N pulse along -x (from 1 s to 4 s here), with
the plant integrated in NumPy (the prediction model, RK4 at 1 ms, thrust limits clamped).
Both controllers are measured side by side in the same run, in lockstep (alternating
steps), so machine noise affects both alike.  Prints, per controller, the
median / p90 / p99 / max of (a) linearization, (b) the QP's data (weighted residual
rows, free thrust response, bounds), (c) the QP solve, (d) the total RTI step, in ms,
and the QP path counts, then the PAC/tracking ratios, and the solve times of the QPs
recorded at a wall impact (with ``--osqp``: what an OSQP seed adds to them).  Runs as ``apc``
runs: one thread per process (set before NumPy starts) and the same warm-up
(:func:`apc_drake.scenarios.run.warm_up`).

    python benchmarks/bench_rti.py [--seconds 6] [--osqp]
"""

from apc_drake import threads

threads.configure_environment()

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from apc_drake.config import NmpcConfig, Scenario  # noqa: E402
from apc_drake.hexarotor.allocation import RobotModel  # noqa: E402
from apc_drake.hexarotor.model import X  # noqa: E402
from apc_drake.nmpc.ocp import OcpModel, hover_reference  # noqa: E402
from apc_drake.nmpc.rti import NmpcController  # noqa: E402
from apc_drake.scenarios.run import warm_up  # noqa: E402

FIELDS = ("t_linearize", "t_condense", "t_solve", "t_total")
LABELS = {"t_linearize": "(a) linearize", "t_condense": "(b) QP data",
          "t_solve": "(c) QP solve", "t_total": "(d) total RTI step"}


def pac_exogenous(nx: int):
    """The states PAC's controller eliminates from its QPs (the recorded QPs are PAC's),
    so that they are solved as the controller solves them."""
    ocp = OcpModel(Scenario().robot, NmpcConfig(), None, True)
    assert ocp.nx == nx, (ocp.nx, nx)
    return ocp.exogenous_states()


class ClosedLoop:
    """One controller and its NumPy plant; :meth:`step` runs one control period."""

    def __init__(self, scenario: Scenario, use_impedance: bool):
        self.robot = RobotModel.from_config(scenario.robot)
        self.ocp = OcpModel(scenario.robot, scenario.nmpc, scenario.impedance, use_impedance)
        self.period = 1.0 / scenario.nmpc.rate
        self.ctl = NmpcController(self.ocp, self.period)
        self.memory = self.ctl.initial_memory()
        self.plant = OcpModel(scenario.robot, scenario.nmpc)     # the robot model, 1 ms RK4
        self.x = np.zeros(X.size)
        self.x[X.p] = [0.4, 0.0, 1.0]
        self.x[X.q] = [1.0, 0.0, 0.0, 0.0]
        self.x[X.gamma] = self.robot.hover_thrust
        self.refs = hover_reference(self.x[X.p], self.ocp.N + 1)
        self.substeps = int(round(self.period / 1e-3))
        self.rows, self.iters, self.shift = [], [], []

    def step(self, k: int):
        t = k * self.period
        x = self.x
        x[X.f] = [-4.0, 0.0, 0.0] if 1.0 <= t < 4.0 else [0.0, 0.0, 0.0]
        t0 = time.perf_counter()
        u, self.memory, info = self.ctl.control(self.memory, x, self.refs)
        wall = time.perf_counter() - t0
        self.shift.append(1e3 * (wall - info.t_total))
        self.rows.append([1e3 * getattr(info, f) for f in FIELDS])
        self.iters.append(self.memory.qp_iterations)
        for _ in range(self.substeps):
            x = self.plant.step(x[None], u[None], 1e-3)[0]
            x[X.gamma] = np.clip(x[X.gamma], self.robot.thrust_min, self.robot.thrust_max)
        self.x = x


def side_by_side(scenario: Scenario, seconds: float) -> dict:
    """PAC and tracking advanced in lockstep (alternating steps), so machine noise hits
    both alike."""
    loops = {"PAC": ClosedLoop(scenario, True), "tracking": ClosedLoop(scenario, False)}
    for k in range(int(seconds * scenario.nmpc.rate)):
        for loop in loops.values():
            loop.step(k)
    return {name: (np.array(l.rows), np.array(l.iters), l.memory.failures, np.array(l.shift),
                   dict(l.ctl.solver.qp.stats), l.memory.inaccurate)
            for name, l in loops.items()}


WALL_QPS = Path(__file__).resolve().parents[1] / "tests" / "data" / "wall_impact_qps.npz"
LQ_KEYS = ("A", "B", "gap", "e0", "Cw", "rw", "U", "lo_t", "hi_t", "lo_u", "hi_u")


def recorded_qps() -> list:
    """The QPs recorded at the shipped wall push's first impact (``tests/data``), as dicts
    of the multiple-shooting data, with ``working`` (the step's hot start) and ``tag``."""
    data = np.load(WALL_QPS)
    qps = []
    for tag in ("sensors", "perfect", "longest"):
        q = {k: data[f"{tag}_{k}"] for k in LQ_KEYS}
        q["working"] = tuple(map(tuple, data[f"{tag}_working"]))
        q["tag"] = tag
        qps.append(q)
    return qps


def osqp_seed(q, settings: dict):
    """OSQP on the QP ``q`` in its sparse multiple-shooting form (states and inputs as
    variables, the dynamics as equality constraints, the thrust bounds on the thrust
    states), through Drake's ``MathematicalProgram`` and ``OsqpSolver``: returns (the
    working set OSQP's point and multipliers suggest, as (row, side) pairs, OSQP's solve
    time in ms, its iterations, its du)."""
    from pydrake.solvers import MathematicalProgram, OsqpSolver, SolverOptions

    A, B, gap, e0, Cw, rw, U = (q[k] for k in LQ_KEYS[:7])
    N, nx, nu = B.shape
    h = 0.1
    g0 = X.gamma.start
    rho = 1e-6
    prog = MathematicalProgram()
    dx = [prog.NewContinuousVariables(nx, f"dx{k}") for k in range(N + 1)]
    du = [prog.NewContinuousVariables(nu, f"du{k}") for k in range(N)]
    for k in range(N + 1):
        prog.AddQuadraticCost(Cw[k].T @ Cw[k], Cw[k].T @ rw[k], dx[k], is_convex=True)
    for k in range(N):
        prog.AddQuadraticCost(rho * np.eye(nu), rho * U[k], du[k], is_convex=True)
    prog.AddLinearEqualityConstraint(np.eye(nx), e0, dx[0])
    cg = np.zeros((N + 1, nu))
    from apc_drake.nmpc import active_set
    active_set.free_thrust(A, gap, e0, g0, nu, cg)
    thrust, rate = [], []
    for k in range(N):
        prog.AddLinearEqualityConstraint(np.hstack([np.eye(nx), -A[k], -B[k]]), gap[k],
                                         np.r_[dx[k + 1], dx[k], du[k]])
        sl = slice(k * nu, (k + 1) * nu)
        thrust.append(prog.AddBoundingBoxConstraint(q["lo_t"][sl] + cg[k + 1],
                                                    q["hi_t"][sl] + cg[k + 1],
                                                    dx[k + 1][g0:g0 + nu]))
        rate.append(prog.AddBoundingBoxConstraint(q["lo_u"][sl], q["hi_u"][sl], du[k]))
    options = SolverOptions()
    for key, value in settings.items():
        options.SetOption(OsqpSolver.id(), key, value)
    solver = OsqpSolver()
    t0 = time.perf_counter()
    result = solver.Solve(prog, None, options)
    ms = 1e3 * (time.perf_counter() - t0)
    x = np.concatenate([result.GetSolution(v) for v in du])
    # OSQP's multipliers (Drake's sign: positive at an active lower bound)
    y = -np.concatenate([result.GetDualSolution(c) for c in thrust + rate])
    n = N * nu
    lo = np.r_[q["lo_t"], q["lo_u"]]
    hi = np.r_[q["hi_t"], q["hi_u"]]
    Ax = np.empty(2 * n)
    active_set.a_times(x, N, nu, h, Ax)
    scale = max(1.0, float(np.max(np.abs(y))))
    pairs = {}
    for r in range(2 * n):
        if abs(y[r]) > 1e-6 * scale:
            pairs[r] = 1 if y[r] > 0 else -1
        elif Ax[r] >= hi[r] - 1e-6 * max(1.0, abs(hi[r])):
            pairs[r] = 1
        elif Ax[r] <= lo[r] + 1e-6 * max(1.0, abs(lo[r])):
            pairs[r] = -1
    details = result.get_solver_details()
    return tuple(sorted(pairs.items())), ms, int(details.iter), x


def osqp_contribution(qps, repeats: int = 3) -> list:
    """What OSQP adds to the exact solve of each QP: the active-set method started from
    the step's hot start alone, against started from OSQP's suggested working set (OSQP
    at the old settings: 25 iterations, eps 1e-4, and run to eps 1e-6 with polishing).
    Rows (tag, seed, iterations, status, solve ms, OSQP ms, OSQP iterations)."""
    from apc_drake.nmpc.qp import MultipleShootingQpSolver

    rows = []
    for q in qps:
        N, nx, nu = q["B"].shape
        solver = MultipleShootingQpSolver(N, nx, nu, 0.1, X.gamma.start, 1e-6,
                                          exogenous=pac_exogenous(nx))
        data = [q[k] for k in LQ_KEYS]
        seeds = [("hot start", q["working"], 0.0, 0)]
        for label, settings in (
                ("OSQP 25 it", {"max_iter": 25, "eps_abs": 1e-4, "eps_rel": 1e-4,
                                "polishing": 0}),
                ("OSQP 1e-6+polish", {"max_iter": 4000, "eps_abs": 1e-6, "eps_rel": 1e-6,
                                      "polishing": 1})):
            times = [osqp_seed(q, settings) for _ in range(repeats)]
            pairs, _, its, _ = times[-1]
            seeds.append((label, pairs, float(np.median([t[1] for t in times])), its))
        for label, working, osqp_ms, osqp_its in seeds:
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                sol = solver.solve(*data, working)
                times.append(1e3 * (time.perf_counter() - t0))
            rows.append((q.get("tag", "?"), label, sol.iterations, sol.status.name,
                         float(np.median(times)), osqp_ms, osqp_its))
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=6.0)
    parser.add_argument("--osqp", action="store_true",
                        help="also measure what an OSQP seed adds on the recorded QPs")
    args = parser.parse_args()
    scenario = Scenario()
    scenario.nmpc = NmpcConfig()
    warm_up()
    side_by_side(scenario, 0.1)   # and a few steps of this loop
    with threads.limited():
        results = side_by_side(scenario, args.seconds)
    print(f"RTI step timings over {args.seconds:g} s at {scenario.nmpc.rate:g} Hz "
          f"(N = {scenario.nmpc.num_intervals}), ms")
    print(f"{'controller':10s} {'quantity':22s} {'median':>8s} {'p90':>8s} {'p99':>8s} {'max':>8s}")
    for name, (rows, iters, failures, shift, paths, inaccurate) in results.items():
        for j, f in enumerate(FIELDS):
            v = rows[:, j]
            print(f"{name:10s} {LABELS[f]:22s} {np.median(v):8.3f} {np.percentile(v, 90):8.3f} "
                  f"{np.percentile(v, 99):8.3f} {np.max(v):8.3f}")
        print(f"{name:10s} {'shift + bookkeeping':22s} {np.median(shift):8.3f} "
              f"{np.percentile(shift, 90):8.3f} {np.percentile(shift, 99):8.3f} "
              f"{np.max(shift):8.3f}")
        print(f"{name:10s} {'QP path counts':22s} {paths}; failed {failures}, "
              f"inaccurate {inaccurate}")
    qps = recorded_qps()
    with threads.limited():
        print("QPs recorded at the wall push's first impact (tests/data/wall_impact_qps.npz), "
              "from the step's hot start, ms:")
        for q in qps:
            N, nx, nu = q["B"].shape
            from apc_drake.nmpc.qp import MultipleShootingQpSolver
            solver = MultipleShootingQpSolver(N, nx, nu, 0.1, X.gamma.start, 1e-6,
                                              exogenous=pac_exogenous(nx))
            times = []
            for _ in range(10):
                t0 = time.perf_counter()
                sol = solver.solve(*(q[k] for k in LQ_KEYS), q["working"])
                times.append(1e3 * (time.perf_counter() - t0))
            print(f"  {q['tag']:8s} {sol.status.name:15s} {sol.iterations:4d} iterations, "
                  f"median {np.median(times):7.2f}  max {max(times):7.2f}  cond {sol.cond:.3g}")
        if args.osqp:
            print("with an OSQP seed (sparse form, Drake MathematicalProgram + OsqpSolver), ms:")
            for tag, label, its, status, ms, osqp_ms, osqp_its in osqp_contribution(qps):
                print(f"  {tag:8s} {label:17s} active set {its:4d} it {ms:7.2f} ms ({status}); "
                      f"OSQP {osqp_ms:7.2f} ms, {osqp_its} it")
    pac, trk = results["PAC"][0], results["tracking"][0]
    print("ratio PAC / tracking of the median: " + ", ".join(
        f"{LABELS[f]} {np.median(pac[:, j]) / np.median(trk[:, j]):.2f}"
        for j, f in enumerate(FIELDS)))


if __name__ == "__main__":
    main()

"""RTI solve-time benchmark: PAC and tracking NMPC over a realistic closed-loop sequence.

Hover, then the free-flight experiment's 4 N pulse along -x (from 1 s to 4 s here), with
the plant integrated in NumPy (the prediction model, RK4 at 1 ms, thrust limits clamped).
Both controllers are measured side by side in the same run, in lockstep (alternating
steps), so machine noise affects both alike.  Prints, per controller, the
median / p90 / p99 / max of (a) linearization, (b) condensing and QP update, (c) the QP
solve, (d) the total RTI step, in ms, and OSQP iteration counts, then the PAC/tracking
ratios, and the solve times of four QPs recorded in wall runs.  Runs as ``apc``
runs: one thread per process (set before NumPy starts) and the same warm-up (:func:`apc_drake.scenarios.run.warm_up`, which also loads the compiled
active-set kernels that only constrained steps use).

    python benchmarks/bench_rti.py [--seconds 6] [--solver osqp]
"""

from apc_drake import threads

threads.configure_environment()

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from apc_drake.config import NmpcConfig, Scenario  # noqa: E402
from apc_drake.hexarotor.allocation import RobotModel, hover_thrusts  # noqa: E402
from apc_drake.hexarotor.model import X  # noqa: E402
from apc_drake.nmpc.ocp import OcpModel, hover_reference  # noqa: E402
from apc_drake.nmpc.rti import NmpcController  # noqa: E402
from apc_drake.scenarios.run import warm_up  # noqa: E402

FIELDS = ("t_linearize", "t_condense", "t_solve", "t_total")
LABELS = {"t_linearize": "(a) linearize", "t_condense": "(b) condense+update",
          "t_solve": "(c) QP solve", "t_total": "(d) total RTI step"}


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


def sparse_qp_times(scenario: Scenario, samples: int = 40):
    """Solve the same RTI QPs in the sparse multiple-shooting form (states and inputs
    as variables, dynamics as equality constraints) through MathematicalProgram + OSQP,
    rebuilding the program's data each step as an RTI would; returns ms per solve."""
    from pydrake.solvers import MathematicalProgram, OsqpSolver, SolverOptions

    from apc_drake.nmpc.rti import shift

    ocp = OcpModel(scenario.robot, scenario.nmpc, scenario.impedance, True)
    robot = RobotModel.from_config(scenario.robot)
    N, nx, nu = ocp.N, ocp.nx, ocp.nu
    ctl = NmpcController(ocp, 1.0 / scenario.nmpc.rate)
    memory = ctl.initial_memory()
    x = np.zeros(X.size)
    x[X.p] = [0.45, 0.0, 1.0]
    x[X.q] = [1.0, 0.0, 0.0, 0.0]
    x[X.gamma] = hover_thrusts(scenario.robot)
    x[X.f] = [-4.0, 0.0, 0.0]
    refs = hover_reference([0.4, 0.0, 1.0], N + 1)
    prog = MathematicalProgram()
    dX = prog.NewContinuousVariables((N + 1) * nx, "dX")
    dU = prog.NewContinuousVariables(N * nu, "dU")
    z = np.r_[dX, dU]
    nz = z.size
    cost = prog.AddQuadraticCost(np.eye(nz), np.zeros(nz), z, is_convex=True)
    nE = (N + 1) * nx
    eq = prog.AddLinearEqualityConstraint(np.zeros((nE, nz)), np.zeros(nE), z)
    box = prog.AddBoundingBoxConstraint(-np.inf, np.inf, z)
    options = SolverOptions()
    for k, v in (("eps_abs", 1e-3), ("eps_rel", 1e-3), ("max_iter", 4000), ("polishing", 0)):
        options.SetOption(OsqpSolver.id(), k, v)
    solver = OsqpSolver()
    times = []
    for i in range(samples):
        _, memory, _ = ctl.control(memory, x, refs)     # move the warm start along
        Xg, Ug = shift(ocp, memory.X, memory.U, ctl.period)
        x0 = np.r_[x, memory.chi]
        Fx, A, B = ocp.step_and_jacobians(Xg[:-1], Ug)
        r, C = ocp.residuals(Xg, refs, jacobian=True)
        rows = ocp.active_rows
        sw = np.sqrt(ocp.weights[rows])
        r, C = r[:, rows] * sw, C[:, rows, :] * sw[:, None]
        t0 = time.perf_counter()
        H = np.zeros((nz, nz))
        g = np.zeros(nz)
        for k in range(N + 1):
            sl = slice(k * nx, (k + 1) * nx)
            H[sl, sl] += C[k].T @ C[k]
            g[sl] += C[k].T @ r[k]
        H[nE:, nE:] += scenario.nmpc.input_weight * np.eye(N * nu)
        g[nE:] += scenario.nmpc.input_weight * Ug.ravel()
        Aeq = np.zeros((nE, nz))
        beq = np.zeros(nE)
        Aeq[:nx, :nx] = np.eye(nx)
        beq[:nx] = x0 - Xg[0]
        for k in range(N):
            r0 = (k + 1) * nx
            Aeq[r0:r0 + nx, k * nx:(k + 1) * nx] = -A[k]
            Aeq[r0:r0 + nx, (k + 1) * nx:(k + 2) * nx] = np.eye(nx)
            Aeq[r0:r0 + nx, nE + k * nu:nE + (k + 1) * nu] = -B[k]
            beq[r0:r0 + nx] = Fx[k] - Xg[k + 1]
        lo = np.full(nz, -np.inf)
        hi = np.full(nz, np.inf)
        for k in range(1, N + 1):
            sl = slice(k * nx + X.gamma.start, k * nx + X.gamma.stop)
            lo[sl] = robot.thrust_min - Xg[k, X.gamma]
            hi[sl] = robot.thrust_max - Xg[k, X.gamma]
        rlo, rhi = robot.thrust_rate_bounds(Xg[:-1, X.gamma])
        lo[nE:] = (rlo - Ug).ravel()
        hi[nE:] = (rhi - Ug).ravel()
        cost.evaluator().UpdateCoefficients(H, g, 0.0, is_convex=True)
        eq.evaluator().UpdateCoefficients(Aeq, beq)
        box.evaluator().set_bounds(lo, hi)
        result = solver.Solve(prog, None, options)
        times.append(1e3 * (time.perf_counter() - t0))
        assert result.is_success(), result.get_solution_result()
    return np.array(times)


WALL_QPS = Path(__file__).resolve().parents[1] / "tests" / "data" / "wall_impact_qps.npz"


def wall_impact_qp_times(repeats: int = 10) -> list:
    """Solve times (ms) of the QPs recorded in wall runs (``tests/data``: the shipped wall
    push's first impact at cond(M) 1.2e10 and 3.3e11, and two grid cells with 76-84
    active bounds), with the extended-precision step and without it: rows (tag, extended,
    status, median, max)."""
    from apc_drake.nmpc import qp as qp_module
    data = np.load(WALL_QPS)
    rows = []
    extended = qp_module.EXTENDED
    for tag in ("sensors", "perfect", "box", "dependent"):
        q = [data[f"{tag}_{k}"] for k in ("M", "c", "lo_t", "hi_t", "lo_u", "hi_u")]
        for use in ([True, False] if extended else [False]):
            qp_module.EXTENDED = use
            try:
                solver = qp_module.CondensedQpSolver(15, 6, 0.1)
                times = []
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    sol = solver.solve(*q)
                    times.append(1e3 * (time.perf_counter() - t0))
            finally:
                qp_module.EXTENDED = extended
            rows.append((tag, use, sol.status.name, float(np.median(times)), max(times)))
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=6.0)
    parser.add_argument("--solver", default="osqp", help="back-end of the constrained steps (osqp, clarabel)")
    parser.add_argument("--sparse", action="store_true",
                        help="also time the sparse (uncondensed) QP form for comparison")
    args = parser.parse_args()
    scenario = Scenario()
    scenario.nmpc = NmpcConfig(qp_solver=args.solver)
    warm_up()
    side_by_side(scenario, 0.1)   # and a few steps of this loop
    with threads.limited():
        results = side_by_side(scenario, args.seconds)
    print(f"RTI step timings over {args.seconds:g} s at {scenario.nmpc.rate:g} Hz "
          f"(N = {scenario.nmpc.num_intervals}, QP solver {args.solver}), ms")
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
    if args.sparse:
        sp = sparse_qp_times(scenario)
        cond = results["PAC"][0]
        print(f"sparse multiple-shooting QP (PAC, {len(sp)} steps, build + OSQP): median "
              f"{np.median(sp):.3f} ms, p90 {np.percentile(sp, 90):.3f}, max {np.max(sp):.3f}; "
              f"condensed (b)+(c) median {np.median(cond[:, 1] + cond[:, 2]):.3f} ms")
    with threads.limited():
        hard = wall_impact_qp_times()
    print("QPs recorded in wall runs (tests/data/wall_impact_qps.npz), ms:")
    for tag, use, status, med, mx in hard:
        print(f"  {tag:8s} extended precision {'on ' if use else 'off'}: {status:15s} "
              f"median {med:7.2f}  max {mx:7.2f}")
    pac, trk = results["PAC"][0], results["tracking"][0]
    print("ratio PAC / tracking of the median: " + ", ".join(
        f"{LABELS[f]} {np.median(pac[:, j]) / np.median(trk[:, j]):.2f}"
        for j, f in enumerate(FIELDS)))


if __name__ == "__main__":
    main()

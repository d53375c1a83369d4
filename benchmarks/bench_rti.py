"""RTI solve-time benchmark: PAC and tracking NMPC over a realistic closed-loop sequence.

Hover, then the free-flight experiment's 4 N pulse along -x (from 1 s to 4 s here), with
the plant integrated in NumPy (the prediction model, RK4 at 1 ms, thrust limits clamped).
Both controllers are measured side by side in the same run.  Prints, per controller, the
median / p90 / p99 / max of (a) linearization, (b) condensing and QP update, (c) the QP
solve, (d) the total RTI step, in ms, and OSQP iteration counts, then the PAC/tracking
ratios.  Single-threaded: the BLAS thread variables are set before NumPy is imported.

    python benchmarks/bench_rti.py [--seconds 6] [--solver osqp]
"""

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[var] = "1"

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from apc_drake.config import NmpcConfig, Scenario  # noqa: E402
from apc_drake.hexarotor.allocation import hover_thrusts  # noqa: E402
from apc_drake.hexarotor.model import ModelParams, X, rk4_step  # noqa: E402
from apc_drake.nmpc.ocp import OcpModel, hover_reference  # noqa: E402
from apc_drake.nmpc.rti import NmpcController  # noqa: E402

FIELDS = ("t_linearize", "t_condense", "t_solve", "t_total")
LABELS = {"t_linearize": "(a) linearize", "t_condense": "(b) condense+update",
          "t_solve": "(c) QP solve", "t_total": "(d) total RTI step"}


def closed_loop(scenario: Scenario, use_impedance: bool, seconds: float, shift_ms: list):
    robot = scenario.robot
    ocp = OcpModel(robot, scenario.nmpc, scenario.impedance, use_impedance)
    period = 1.0 / scenario.nmpc.rate
    ctl = NmpcController(ocp, period)
    P = ModelParams.from_config(robot)
    x = np.zeros(X.size)
    x[X.p] = [0.4, 0.0, 1.0]
    x[X.q] = [1.0, 0.0, 0.0, 0.0]
    x[X.gamma] = hover_thrusts(robot)
    refs = hover_reference(x[X.p], ocp.N + 1)
    substeps = int(round(period / 1e-3))
    rows, iters = [], []
    for k in range(int(seconds * scenario.nmpc.rate)):
        t = k * period
        x[X.f] = [-4.0, 0.0, 0.0] if 1.0 <= t < 4.0 else [0.0, 0.0, 0.0]
        t0 = time.perf_counter()
        u, info = ctl.control(x, refs)
        wall = time.perf_counter() - t0
        shift_ms.append(1e3 * (wall - info.t_total))
        rows.append([getattr(info, f) for f in FIELDS])
        iters.append(info.qp_iterations)
        for _ in range(substeps):
            x = rk4_step(x[None], u[None], 1e-3, P)[0]
            x[X.gamma] = np.clip(x[X.gamma], robot.thrust_min, robot.thrust_max)
    return 1e3 * np.array(rows), np.array(iters), ctl.failures


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=6.0)
    parser.add_argument("--solver", default="osqp", help="QP back-end (osqp, clarabel, scs)")
    args = parser.parse_args()
    scenario = Scenario()
    scenario.nmpc = NmpcConfig(qp_solver=args.solver)
    # warm-up: compile the numba kernels, build the OSQP path once
    closed_loop(scenario, True, 0.1, [])
    results = {}
    for name, use_imp in (("PAC", True), ("tracking", False)):
        shift = []
        results[name] = closed_loop(scenario, use_imp, args.seconds, shift) + (np.array(shift),)
    print(f"RTI step timings over {args.seconds:g} s at {scenario.nmpc.rate:g} Hz "
          f"(N = {scenario.nmpc.num_intervals}, QP solver {args.solver}), ms")
    print(f"{'controller':10s} {'quantity':22s} {'median':>8s} {'p90':>8s} {'p99':>8s} {'max':>8s}")
    for name, (rows, iters, failures, shift) in results.items():
        for j, f in enumerate(FIELDS):
            v = rows[:, j]
            print(f"{name:10s} {LABELS[f]:22s} {np.median(v):8.3f} {np.percentile(v, 90):8.3f} "
                  f"{np.percentile(v, 99):8.3f} {np.max(v):8.3f}")
        print(f"{name:10s} {'shift + bookkeeping':22s} {np.median(shift):8.3f} "
              f"{np.percentile(shift, 90):8.3f} {np.percentile(shift, 99):8.3f} "
              f"{np.max(shift):8.3f}")
        print(f"{name:10s} {'QP iterations':22s} {np.median(iters):8.0f} "
              f"{np.percentile(iters, 90):8.0f} {np.percentile(iters, 99):8.0f} "
              f"{np.max(iters):8.0f}   failures {failures}")
    pac, trk = results["PAC"][0], results["tracking"][0]
    print("ratio PAC / tracking of the median: " + ", ".join(
        f"{LABELS[f]} {np.median(pac[:, j]) / np.median(trk[:, j]):.2f}"
        for j, f in enumerate(FIELDS)))


if __name__ == "__main__":
    main()

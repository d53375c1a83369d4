"""The QP of one RTI step, in its multiple-shooting form, and how it is solved exactly.

The QP of one Gauss-Newton RTI step (see :mod:`apc_drake.nmpc.rti`) keeps the state
deviations as variables, with the linearized dynamics as equality constraints:

    minimize    sum_k 1/2 || rw_k + Cw_k dx_k ||^2 + 1/2 rho || U_k + du_k ||^2
    subject to  dx_0 = e0,   dx_{k+1} = A_k dx_k + B_k du_k + g_k
                lo_t <= A_t du <= hi_t      (thrust bounds at the nodes, eq. 6f)
                lo_u <=     du <= hi_u      (thrust-rate bounds, eq. 6g)

(``Cw``, ``rw`` the weighted residual rows and residuals of eq. 8, ``rho`` the input
weight, ``A_t = h kron(tril(ones(N, N)), I_nu)``: the thrusts are integrated exactly
from the rates).  It is solved by :mod:`apc_drake.nmpc.active_set`: a primal active-set
method whose equality-constrained subproblems are solved by a Riccati recursion.

How a step is solved: first the states the inputs never reach (PAC's held force and
impedance states: their deviations follow from ``e0`` alone) are eliminated exactly,
so the recursion carries 19 of PAC's 28 states (its cost grows with their cube); then

1. **Unconstrained.**  The Riccati recursion with no bound held gives the exact
   minimizer; if it satisfies every bound it is the solution (the KKT conditions hold
   with zero multipliers).  The common case in free flight.
2. **Hot start.**  Otherwise the previous step's working set (the warm start moves by a
   twenty-fifth of a shooting interval per control period, so it rarely changes) is held:
   if its subproblem's solution is feasible and every multiplier has the right sign, it
   is the solution.
3. **Interior point, then active set.**  Otherwise a primal-dual interior-point method
   (:mod:`apc_drake.nmpc.interior`: Mehrotra's predictor-corrector on the same
   Riccati recursion, ``nmpc.qp_interior_iterations`` iterations) finds the new active
   set in a number of iterations that does not grow with how much it changed, and the
   active-set method runs from its point made feasible, with the bounds whose
   multiplier exceeds their slack as its working set, adding and dropping bounds until
   the KKT conditions hold.  Measured on the 1475 QPs of a saturated-cell run and a
   wall-push run that reached this stage: at most 4 active-set iterations after the
   interior-point stage (median 1), up to 152 (median 13) from the hot start alone,
   each iteration of either a Riccati factorization; the slowest QP 3.5 ms against
   17.5 ms (best of two solves each, one process, the machine at a load of 3.7).  With
   ``nmpc.qp_interior_iterations: 0`` the active-set method runs from the hot start
   alone.
4. **OSQP, when the active-set method stops unverified** (its iteration cap
   ``nmpc.qp_max_iter``, or a wrong sign it had already taken back): the same QP, in
   this sparse form, is a Drake ``MathematicalProgram`` (built once, its coefficients
   updated) solved by Drake's ``OsqpSolver``; the working set its solution and
   multipliers suggest starts the active-set method once more.  Measured on the
   recorded wall-impact QPs (``benchmarks/bench_rti.py --osqp``), OSQP does not earn a
   place on every constrained step: its 25-iteration point cost 13-19 ms and left the
   active-set method more iterations on 2 of 3 QPs than the hot start; run to 1e-6
   with polishing it needed 0.8 s.  In the closed-loop runs this stage was never
   reached.

Why this form (measured, ``benchmarks/bench_rti.py``, ``tests/test_qp_accuracy.py``):
the condensed form (state deviations eliminated, ``du`` the only variables) holds the
prediction's sensitivities, which at a wall grow about 1e7-fold over the horizon (the
held force makes the pitch an inverted pendulum); its least-squares matrix reached
cond 1e10-1e12 and double precision could no longer decide the multipliers' signs
without extended-precision refinement.  The recursion factorizes only the 6 x 6 stage
Hessians ``rho I + B' P B``, whose condition number is the ``cond`` reported here.

A deadline (``time.monotonic()``) stops stage 3 between two iterations (of either
method) with its current point made feasible, which satisfies every bound
(``QpStatus.DEADLINE``): the controller's ``nmpc.deadline_fallback`` sets it so that a
step ends within its budget.

Every solve reports a :class:`QpStatus`; "inaccurate" (the method stopped without
verifying the KKT conditions: iteration cap, or a multiplier of the wrong sign it had
already taken back), "infeasible", "not convex" and "non-finite" are never reported as
success.  An inaccurate step's point satisfies every bound (the method's iterates stay
feasible).
"""

from __future__ import annotations

import dataclasses as dc
import enum

import numpy as np
from pydrake.solvers import MathematicalProgram, OsqpSolver, SolutionResult, SolverOptions

from apc_drake.nmpc import active_set, interior

PRIMAL_TOL = 1e-8
"""Allowed bound violation of an accepted solution (N or N/s, relative above 1)."""
DUAL_TOL = 1e-9
"""Allowed wrong-sign multiplier, relative to the largest multiplier (or 1)."""
STATIONARITY_TOL = 1e-6
"""Allowed stationarity residual of an accepted solution, relative to the largest
gradient entry (or 1)."""
IPM_ITERATIONS = 14
"""Iteration cap of the interior-point stage (0: no such stage)."""
MAX_ITERATIONS = 500
"""Default iteration cap of the active-set method (``nmpc.qp_max_iter``; each iteration
adds or drops bounds; the recorded wall-impact QPs take up to 120 from their hot
start)."""


class QpStatus(enum.IntEnum):
    """Outcome of one QP solve (the values appear on the ``solver_status`` port)."""

    OK_UNCONSTRAINED = 0
    """No bound active: the exact minimizer."""
    OK_CONSTRAINED = 1
    """Bounds active: the exact solution of the QP, its KKT conditions verified."""
    INACCURATE = 2
    """A feasible point came back but the KKT conditions were not verified (the
    active-set method's iteration cap ``nmpc.qp_max_iter`` among them: its iterates
    satisfy every bound, so a capped step is applied and counted, never failed)."""
    ITERATION_LIMIT = 3
    """Not produced by this solver (see ``INACCURATE``); the value stays reserved on the
    ``solver_status`` port."""
    INFEASIBLE = 4
    NOT_CONVEX = 5
    """A stage Hessian ``rho I + B' P B`` is not numerically positive definite: with
    ``nmpc.input_weight: 0``, or when the cost-to-go ``P`` grows so large that the
    rounding of ``B' P B`` exceeds ``rho`` (a prediction that diverges over the horizon:
    seen with the ``environment`` force model when its surface estimate collapsed,
    docs/force_models.md)."""
    NON_FINITE = 6
    DEADLINE = 7
    """Stopped at the solve's deadline (``deadline`` of
    :meth:`MultipleShootingQpSolver.solve`): the point satisfies every bound but its KKT
    conditions are not verified; ``working`` is the working set it stopped with."""

    @property
    def ok(self) -> bool:
        return self in (QpStatus.OK_UNCONSTRAINED, QpStatus.OK_CONSTRAINED)


@dc.dataclass
class QpSolution:
    du: np.ndarray | None
    status: QpStatus
    iterations: int = 0
    """Iterations of the active-set method (0 on the unconstrained and hot-start paths)."""
    working: tuple = ()
    """The verified working set, pairs ``(row, side)``: the next step's hot start."""
    cond: float = float("nan")
    """The largest 1-norm condition number of the stage Hessians ``rho I + B_k' P_{k+1}
    B_k`` the Riccati recursion factorized for the solution (the only matrices the
    solve factorizes; within a factor nu of the 2-norm one); inf when one is not
    positive definite, nan without a solve."""
    path: str = ""
    """``unconstrained``, ``hot_start``, ``active_set`` or ``osqp`` (stages 1-4 of the
    module docstring)."""


_PATHS = {active_set.PATH_UNCONSTRAINED: "unconstrained", active_set.PATH_HOT_START: "hot_start",
          active_set.PATH_ACTIVE_SET: "active_set", active_set.PATH_INTERIOR: "interior"}

OSQP_SETTINGS = {"eps_abs": 1e-6, "eps_rel": 1e-6, "max_iter": 2000, "polishing": 1,
                 "verbose": 0}
"""Drake ``OsqpSolver`` options of stage 4 (module docstring): tight, with OSQP's own
polishing, so that its active set is the optimum's as often as possible."""


class SparseProgram:
    """The QP of the module docstring as a Drake ``MathematicalProgram``: the state and
    input deviations as variables, a quadratic cost per node and per input, the
    linearized dynamics as equality constraints, the thrust bounds on the thrust states
    and the rate bounds on the inputs.  Built once; :meth:`solve` updates every
    coefficient and bound and solves it with Drake's ``OsqpSolver``."""

    def __init__(self, N: int, nx: int, nu: int, g0: int, h: float):
        self.N, self.nx, self.nu, self.g0, self.h = N, nx, nu, g0, float(h)
        prog = self.prog = MathematicalProgram()
        self.dx = [prog.NewContinuousVariables(nx, f"dx{k}") for k in range(N + 1)]
        self.du = [prog.NewContinuousVariables(nu, f"du{k}") for k in range(N)]
        self.state_cost = [prog.AddQuadraticCost(np.eye(nx), np.zeros(nx), v, is_convex=True)
                           for v in self.dx]
        self.input_cost = [prog.AddQuadraticCost(np.eye(nu), np.zeros(nu), v, is_convex=True)
                           for v in self.du]
        self.initial = prog.AddLinearEqualityConstraint(np.eye(nx), np.zeros(nx), self.dx[0])
        block = np.zeros((nx, 2 * nx + nu))
        self.dynamics = [prog.AddLinearEqualityConstraint(
            block, np.zeros(nx), np.r_[self.dx[k + 1], self.dx[k], self.du[k]])
            for k in range(N)]
        inf = np.full(nu, np.inf)
        self.thrust = [prog.AddBoundingBoxConstraint(-inf, inf, v[g0:g0 + nu])
                       for v in self.dx[1:]]
        self.rate = [prog.AddBoundingBoxConstraint(-inf, inf, v) for v in self.du]
        self.solver = OsqpSolver()
        self.options = SolverOptions()
        for key, value in OSQP_SETTINGS.items():
            self.options.SetOption(OsqpSolver.id(), key, value)

    def solve(self, A, B, gap, e0, Q, q, U, rho, cg, lo_t, hi_t, lo_u, hi_u):
        """Solve with OSQP; returns the working set its point and multipliers suggest, as
        (row, side) pairs in the rows of :mod:`apc_drake.nmpc.active_set`, or None when
        OSQP reports the QP infeasible or its numbers are not finite."""
        N, nx, nu = self.N, self.nx, self.nu
        eye = np.eye(nx)
        for k in range(N + 1):
            self.state_cost[k].evaluator().UpdateCoefficients(Q[k], q[k], 0.0, is_convex=True)
        for k in range(N):
            self.input_cost[k].evaluator().UpdateCoefficients(rho * np.eye(nu), rho * U[k], 0.0,
                                                              is_convex=True)
            self.dynamics[k].evaluator().UpdateCoefficients(np.hstack([eye, -A[k], -B[k]]),
                                                            gap[k])
            sl = slice(k * nu, (k + 1) * nu)
            self.thrust[k].evaluator().set_bounds(lo_t[sl] + cg[k + 1], hi_t[sl] + cg[k + 1])
            self.rate[k].evaluator().set_bounds(lo_u[sl], hi_u[sl])
        self.initial.evaluator().UpdateCoefficients(eye, e0)
        result = self.solver.Solve(self.prog, None, self.options)
        if result.get_solution_result() in (
                SolutionResult.kInfeasibleConstraints, SolutionResult.kUnbounded,
                SolutionResult.kInfeasibleOrUnbounded, SolutionResult.kDualInfeasible):
            return None
        # solved, or stopped at its iteration cap: either way only a guess of the
        # working set, which the active-set method verifies
        du = np.concatenate([result.GetSolution(v) for v in self.du])
        # OSQP's multipliers: Drake's sign is positive at an active lower bound
        y = -np.concatenate([result.GetDualSolution(c) for c in self.thrust + self.rate])
        if not (np.isfinite(du).all() and np.isfinite(y).all()):
            return None
        n = N * nu
        lo, hi = np.r_[lo_t, lo_u], np.r_[hi_t, hi_u]
        Ax = np.empty(2 * n)
        active_set.a_times(du, N, nu, float(self.h), Ax)
        scale = max(1.0, float(np.max(np.abs(y))))
        tol = 1e-6 * np.maximum(1.0, np.maximum(np.abs(lo), np.abs(hi)))
        pairs = []
        for r in range(2 * n):
            if abs(y[r]) > 1e-6 * scale:
                pairs.append((r, 1 if y[r] > 0 else -1))
            elif Ax[r] >= hi[r] - tol[r]:
                pairs.append((r, 1))
            elif Ax[r] <= lo[r] + tol[r]:
                pairs.append((r, -1))
        return tuple(pairs)


class MultipleShootingQpSolver:
    """Solves the QP of one RTI step (module docstring); built once, called every step.

    ``num_intervals`` N, ``num_states`` nx, ``num_inputs`` nu, the shooting interval
    ``interval`` h, ``thrust_start``: the state index of the first rotor thrust (the
    thrusts are states ``thrust_start .. thrust_start + nu - 1`` with ``d gamma/dt =
    u``), ``input_weight`` rho, ``exogenous``: the indices of the states no input
    reaches (structurally: no input in their dynamics, and no state an input reaches;
    eliminated exactly before the recursion; giving a state an input does reach gives
    a wrong solution, the thrusts are refused).  Keeps no memory between calls (the
    controller does), so the same data give the same result.
    """

    def __init__(self, num_intervals: int, num_states: int, num_inputs: int, interval: float,
                 thrust_start: int, input_weight: float, max_iterations: int = MAX_ITERATIONS,
                 exogenous=(), ipm_iterations: int = IPM_ITERATIONS):
        self.N, self.nx, self.nu = int(num_intervals), int(num_states), int(num_inputs)
        self.h = float(interval)
        self.g0 = int(thrust_start)
        si = np.unique(np.asarray(exogenous, dtype=np.int64))
        if si.size and (si[0] < 0 or si[-1] >= self.nx):
            raise ValueError(f"exogenous: state indices must be in [0, {self.nx}), got {si}")
        if np.isin(np.arange(self.g0, self.g0 + self.nu), si).any():
            raise ValueError("exogenous: the thrusts are driven by the inputs")
        self._si = si
        self._ci = np.setdiff1d(np.arange(self.nx), si)
        """The states the inputs never reach (``exogenous``, from the model's structure:
        :meth:`apc_drake.nmpc.ocp.OcpModel.exogenous_states`) are eliminated before the
        Riccati recursion (:func:`apc_drake.nmpc.active_set.eliminate_exogenous`): its
        cost grows with the cube of the states it carries (PAC: 19 of 28)."""
        nc, N = self._ci.size, self.N
        self._g0r = int(np.searchsorted(self._ci, self.g0))
        self._reduced = (np.zeros((N, nc, nc)), np.zeros((N, nc, self.nu)), np.zeros((N, nc)),
                         np.zeros(nc), np.zeros((N + 1, nc, nc)), np.zeros((N + 1, nc)),
                         np.zeros((N + 1, si.size)))
        self.rho = float(input_weight)
        self.max_iterations = int(max_iterations)
        self.n = self.N * self.nu
        n1 = self.N + 1
        self._Q = np.zeros((n1, self.nx, self.nx))
        self._q = np.zeros((n1, self.nx))
        self._cg = np.zeros((n1, self.nu))
        self._du = np.zeros(self.n)
        self._wside = np.zeros(2 * self.n, np.int64)
        self._hot = np.zeros(2 * self.n, np.int64)
        self._wk = active_set._workspace(self.N, nc, self.nu)
        self._iwk = interior.workspace(self.N, nc, self.nu)
        self.ipm_iterations = int(ipm_iterations)
        self._program = None          # the MathematicalProgram of stage 4, made when needed
        self.stats = {"unconstrained": 0, "hot_start": 0, "active_set": 0, "interior": 0,
                      "osqp": 0, "failed": 0, "inaccurate": 0, "deadline": 0, "iterations": 0,
                      "interior_iterations": 0}
        """Counts of solves by path (``unconstrained``, ``hot_start``: the previous
        working set verified, ``active_set``: from the hot start alone, ``interior``:
        through the interior-point stage, ``osqp``: verified after the OSQP stage), of
        ``failed`` and ``inaccurate`` ones, of those stopped at their ``deadline``, and
        the total active-set ``iterations`` and ``interior_iterations``."""

    def free_thrust(self, A, gap, e0) -> np.ndarray:
        """The thrusts' free response (du = 0) at the nodes, (N+1, nu) deviations; the
        thrust bounds' ``lo_t``, ``hi_t`` are relative to it.  Valid until the next
        call."""
        active_set.free_thrust(A, gap, e0, self.g0, self.nu, self._cg)
        return self._cg

    def solve(self, A, B, gap, e0, Cw, rw, U, lo_t, hi_t, lo_u, hi_u, working=(),
              cg=None, deadline: float = np.inf) -> QpSolution:
        """Solve the QP of the module docstring: dynamics ``A`` (N, nx, nx), ``B`` (N, nx,
        nu), gaps ``gap`` (N, nx), initial deviation ``e0``; weighted residual rows
        ``Cw`` (N+1, m, nx) and residuals ``rw`` (N+1, m); the guess's inputs ``U`` (N,
        nu) of the input cost; bounds on the stacked inputs.  ``working`` is the hot
        start (the previous ``QpSolution.working``); ``cg`` the thrusts' free response
        if :meth:`free_thrust` was called for these data; ``deadline``, a time of
        ``time.monotonic()``, stops the active-set method when the clock passes it
        (``QpStatus.DEADLINE``; the default ``inf``: never).  Never raises on numerical
        trouble: the status says what happened."""
        return self.solve_stacked(A, B, gap, e0, Cw, rw, U, np.concatenate((lo_t, lo_u)),
                                  np.concatenate((hi_t, hi_u)), working, cg, deadline)

    def solve_stacked(self, A, B, gap, e0, Cw, rw, U, lo, hi, working=(), cg=None,
                      deadline: float = np.inf) -> QpSolution:
        """:meth:`solve` with the bounds stacked: ``lo``, ``hi`` (2 N nu) hold the thrust
        rows, then the rate rows (as the RTI step builds them)."""
        n = self.n
        lo_t, lo_u, hi_t, hi_u = lo[:n], lo[n:], hi[:n], hi[n:]
        if not (lo <= hi + PRIMAL_TOL).all():      # crossed bounds, or NaN
            self.stats["failed"] += 1
            return QpSolution(None, QpStatus.INFEASIBLE)
        if not active_set.all_finite(A, B, gap, e0, Cw, rw, U):
            self.stats["failed"] += 1
            return QpSolution(None, QpStatus.NON_FINITE)
        active_set.stage_costs(Cw, rw, self._Q, self._q)
        if cg is None:
            cg = self.free_thrust(A, gap, e0)
        if self._si.size:
            Ar, Br, gapr, e0r, Qr, qr, xs = self._reduced
            active_set.eliminate_exogenous(A, B, gap, e0, self._Q, self._q, self._ci,
                                           self._si, Ar, Br, gapr, e0r, Qr, qr, xs)
            reduced = (Ar, Br, gapr, e0r, Qr, qr, self._g0r)
        else:
            reduced = (A, B, gap, e0, self._Q, self._q, self.g0)
        status, path, its, cond = self._active_set(reduced, U, cg, lo, hi, working,
                                                   deadline)
        name = _PATHS[path]
        if path == active_set.PATH_INTERIOR:
            self.stats["interior_iterations"] += int(self._iwk[-1][0])
        if status in (active_set.STATUS_ITERATION_LIMIT, active_set.STATUS_CYCLING,
                      active_set.STATUS_DEPENDENT):
            # stage 4: OSQP's working set starts the method once more
            if self._program is None:
                self._program = SparseProgram(self.N, self.nx, self.nu, self.g0, self.h)
            first = self._du.copy()
            guess = self._program.solve(A, B, gap, e0, self._Q, self._q, U, self.rho, cg,
                                        lo_t, hi_t, lo_u, hi_u)
            if guess is not None:
                again, _, more, cond2 = self._active_set(reduced, U, cg, lo, hi, guess,
                                                         deadline)
                its += more
                if again == active_set.STATUS_CONVERGED:
                    status, name, cond = again, "osqp", cond2
                else:
                    self._du[:] = first
        du = self._du.copy()
        self.stats["iterations"] += its
        if status == active_set.STATUS_DEADLINE:
            # the point and its working set: the next step's hot start goes on from here
            self.stats["deadline"] += 1
            w = self._wside
            pairs = tuple((int(r), int(w[r])) for r in np.flatnonzero(w))
            return QpSolution(du, QpStatus.DEADLINE, its, pairs, cond, name)
        if status == active_set.STATUS_NOT_CONVEX:
            self.stats["failed"] += 1
            return QpSolution(None, QpStatus.NOT_CONVEX, its, cond=float("inf"), path=name)
        if status == active_set.STATUS_INFEASIBLE:
            self.stats["failed"] += 1
            return QpSolution(None, QpStatus.INFEASIBLE, its, cond=cond, path=name)
        if not np.isfinite(du).all():
            self.stats["failed"] += 1
            return QpSolution(None, QpStatus.NON_FINITE, its, cond=cond, path=name)
        if status != active_set.STATUS_CONVERGED:
            self.stats["inaccurate"] += 1
            return QpSolution(du, QpStatus.INACCURATE, its, cond=cond, path=name)
        self.stats[name] += 1
        if path == active_set.PATH_UNCONSTRAINED:
            return QpSolution(du, QpStatus.OK_UNCONSTRAINED, 0, (), cond, name)
        w = self._wside
        pairs = tuple((int(r), int(w[r])) for r in np.flatnonzero(w))
        return QpSolution(du, QpStatus.OK_CONSTRAINED, its, pairs, cond, name)

    def _active_set(self, data, U, cg, lo, hi, working, deadline=np.inf):
        """Stages 1-3 (:func:`apc_drake.nmpc.active_set.solve_step`) on ``data`` (the
        dynamics, costs and thrust index, with the exogenous states eliminated) from the
        hot start ``working``: (status, path, iterations, cond); the point in
        ``self._du``, the working set in ``self._wside``."""
        A, B, gap, e0, Q, q, g0 = data
        hot = self._hot
        hot[:] = 0
        for row, side in working:
            hot[row] = side
        status, path, its, cond, _ = active_set.solve_step(
            A, B, gap, e0, Q, q, U, self.rho, self.h, g0, cg, lo, hi, hot,
            self.max_iterations, PRIMAL_TOL, DUAL_TOL, STATIONARITY_TOL, self._du, self._wside,
            float(deadline), self._wk, self.ipm_iterations, self._iwk)
        return status, path, its, cond


def warm_up() -> None:
    """Compile the kernels (or load them from numba's cache)."""
    active_set.warm_up()

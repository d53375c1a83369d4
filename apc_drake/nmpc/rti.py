"""Real-time-iteration SQP for the NMPC of eq. 6-8, with the QP on Drake's MathematicalProgram.

One Gauss-Newton QP per control step (RTI), warm-started from the previous solution
shifted by the control period.  Formulation (chosen by measurement, see
``benchmarks/bench_rti.py``): multiple shooting linearized at the warm start, then
*condensed*: the state deviations are eliminated through the linearized dynamics,
leaving the ``N * 6`` thrust-rate deviations ``du`` as the only QP variables.  The QP

    minimize    || l + L du ||^2 + lm ||du||^2
    subject to  gamma_min <= gamma_k + c_k + h sum_{j<k} du_j <= gamma_max   (eq. 6f)
                u_min(gamma_k) <= u_k + du_k <= u_max(gamma_k)                 (eq. 6g)

is one persistent ``MathematicalProgram`` (built once; every step updates the cost with
``UpdateCoefficients`` and the bounds with ``set_bounds``) solved by Drake's
``OsqpSolver`` by default.  ``lm`` (``nmpc.step_regularization``) is a
Levenberg-Marquardt term on the *step*: it vanishes at convergence, so it does not change
the solution of the OCP, and it keeps the QP well enough conditioned for OSQP.

Failure handling: a QP that fails, hits its iteration cap, returns non-finite values or
has a non-finite linearization is rejected; :class:`NmpcController` then applies the
shifted previous solution, counts the failure and, after ``max_consecutive_failures`` in a
row, resets the warm start to a hover-like guess.  A warm start that has diverged
(non-finite, or beyond :data:`DIVERGED`) is replaced by the cold-start guess at once.
Non-finite state, force or reference inputs are treated like a failed QP (status
``invalid_input``) instead of raising inside the control loop.
"""

from __future__ import annotations

import dataclasses as dc
import time

import numpy as np
from pydrake.solvers import (ClarabelSolver, MathematicalProgram, OsqpSolver, ScsSolver,
                             SolverOptions)

from apc_drake.hexarotor import kernels
from apc_drake.hexarotor.model import X
from apc_drake.nmpc.ocp import OcpModel

QP_SOLVERS = {"osqp": OsqpSolver, "clarabel": ClarabelSolver, "scs": ScsSolver}
"""QP back-ends by name (any Drake solver that accepts a convex QP)."""

DIVERGED = 1e6
"""A warm start with any entry beyond this magnitude is discarded (cold start)."""

STATUS_OK = 0
STATUS_QP_FAILED = 1
STATUS_INVALID_INPUT = 2
STATUS_NAMES = {STATUS_OK: "ok", STATUS_QP_FAILED: "qp_failed",
                STATUS_INVALID_INPUT: "invalid_input"}


@dc.dataclass
class QpResult:
    """Outcome of one RTI step."""

    X: np.ndarray              # (N+1, nx) state trajectory after the step
    U: np.ndarray              # (N, 6) thrust-rate trajectory after the step
    ok: bool
    qp_iterations: int
    t_linearize: float         # seconds
    t_condense: float
    t_solve: float
    t_total: float


class RtiSolver:
    """The persistent condensed QP and one Gauss-Newton RTI step on it."""

    def __init__(self, ocp: OcpModel):
        self.ocp = ocp
        cfg = ocp.nmpc
        N, nu, h = ocp.N, ocp.nu, ocp.h
        self.nU = N * nu
        if cfg.qp_solver not in QP_SOLVERS:
            raise ValueError(f"nmpc.qp_solver: unknown QP solver {cfg.qp_solver!r}; "
                             f"choose one of {sorted(QP_SOLVERS)}")
        self.solver = QP_SOLVERS[cfg.qp_solver]()
        if not self.solver.available() or not self.solver.enabled():
            raise ValueError(f"nmpc.qp_solver: {cfg.qp_solver!r} is not available in this Drake")
        self.prog = MathematicalProgram()
        self.du = self.prog.NewContinuousVariables(self.nU, "du")
        self.cost = self.prog.AddQuadraticCost(np.eye(self.nU), np.zeros(self.nU), self.du,
                                               is_convex=True)
        # thrust at node k = 1..N: gamma_k^guess + c_k + h * sum_{j<k} du_j  (exact: eq. 3)
        self.A_thrust = h * np.kron(np.tril(np.ones((N, N))), np.eye(nu))
        self.thrust_con = self.prog.AddLinearConstraint(
            self.A_thrust, -np.inf * np.ones(self.nU), np.inf * np.ones(self.nU), self.du)
        self.rate_con = self.prog.AddBoundingBoxConstraint(
            -np.inf * np.ones(self.nU), np.inf * np.ones(self.nU), self.du)
        self.options = SolverOptions()
        sid = self.solver.solver_id()
        if cfg.qp_solver == "osqp":
            self.options.SetOption(sid, "max_iter", int(cfg.qp_max_iter))
            self.options.SetOption(sid, "eps_abs", float(cfg.qp_eps_abs))
            self.options.SetOption(sid, "eps_rel", float(cfg.qp_eps_rel))
            self.options.SetOption(sid, "polishing", int(cfg.qp_polishing))
            self.options.SetOption(sid, "adaptive_rho_interval", int(cfg.qp_adaptive_rho_interval))
            self.options.SetOption(sid, "check_termination", int(cfg.qp_check_termination))
            self.options.SetOption(sid, "warm_starting", 1)
            self.options.SetOption(sid, "verbose", 0)
        self._zero_guess = np.zeros(self.nU)

    def step(self, x0: np.ndarray, refs: np.ndarray, Xg: np.ndarray, Ug: np.ndarray) -> QpResult:
        """One RTI step from the guess (Xg, Ug) for initial state ``x0`` (nx) and
        references ``refs`` (N+1, 19).  Returns the updated trajectories.  The QP's primal
        warm start is du = 0, i.e. the (shifted) guess itself."""
        ocp = self.ocp
        N, nu = ocp.N, ocp.nu
        t0 = time.perf_counter()
        # --- linearization: all shooting nodes at once
        Fx, A, B = ocp.step_and_jacobians(Xg[:-1], Ug)
        r, C = ocp.residuals(Xg, refs, jacobian=True)
        rows = ocp.active_rows
        sw = np.sqrt(ocp.weights[rows])
        r = r[:, rows] * sw
        C = C[:, rows, :] * sw[:, None]
        t1 = time.perf_counter()
        # --- condensing: dX_k = c_k + S_k du (compiled kernel)
        S, c, L, l = kernels.condense(np.ascontiguousarray(A), np.ascontiguousarray(B),
                                      np.ascontiguousarray(Fx - Xg[1:]), x0 - Xg[0],
                                      np.ascontiguousarray(C), np.ascontiguousarray(r), nu)
        H = L.T @ L
        H[np.diag_indices_from(H)] += ocp.nmpc.step_regularization
        g = L.T @ l
        tmin, tmax = ocp.thrust_bounds()
        gam = Xg[1:, X.gamma] + c[1:, X.gamma]
        self.thrust_con.evaluator().set_bounds(
            (tmin - gam).reshape(-1), (tmax - gam).reshape(-1))
        lo, hi = ocp.rate_bounds(Xg[:-1, X.gamma])
        self.rate_con.evaluator().set_bounds((lo - Ug).reshape(-1), (hi - Ug).reshape(-1))
        t2 = time.perf_counter()
        if not (np.all(np.isfinite(H)) and np.all(np.isfinite(g))):
            # a diverged linearization point (e.g. RK4 unstable at a huge angular rate):
            # report a failure without handing garbage to the QP solver
            return QpResult(Xg, Ug, False, 0, t1 - t0, t2 - t1, 0.0, t2 - t0)
        self.cost.evaluator().UpdateCoefficients(H, g, 0.0, is_convex=True)
        # --- QP
        result = self.solver.Solve(self.prog, self._zero_guess, self.options)
        t3 = time.perf_counter()
        du = result.GetSolution(self.du)
        iterations = _qp_iterations(result)
        ok = bool(result.is_success()) and bool(np.all(np.isfinite(du)))
        if ok:
            Xn = Xg + c + S @ du
            q = Xn[:, X.q]
            Xn[:, X.q] = q / np.linalg.norm(q, axis=1, keepdims=True)
            Un = Ug + du.reshape(N, nu)
        else:
            Xn, Un = Xg, Ug
        t4 = time.perf_counter()
        return QpResult(Xn, Un, ok, iterations, t1 - t0, t2 - t1, t3 - t2, t4 - t0)


def _qp_iterations(result) -> int:
    try:
        return int(result.get_solver_details().iter)
    except AttributeError:
        return -1


def shift(ocp: OcpModel, Xs: np.ndarray, Us: np.ndarray, dt: float):
    """The trajectory advanced by ``dt`` (< h): interpolate nodes, extend the last one."""
    a = dt / ocp.h
    Xn_end = ocp.step(Xs[-1:], Us[-1:])[0]
    Xnext = np.vstack([Xs[1:], Xn_end[None]])
    Xsh = (1.0 - a) * Xs + a * Xnext
    q = Xsh[:, X.q]
    Xsh[:, X.q] = q / np.linalg.norm(q, axis=1, keepdims=True)
    Ush = np.vstack([(1.0 - a) * Us[:-1] + a * Us[1:], Us[-1:]])
    return Xsh, Ush


def initial_guess(ocp: OcpModel, x0: np.ndarray):
    """A cold-start guess: the state held at x0 (velocities zeroed), zero thrust rates."""
    Xs = np.tile(x0, (ocp.N + 1, 1))
    Us = np.zeros((ocp.N, ocp.nu))
    return Xs, Us


@dc.dataclass
class ControlInfo:
    """What one control step reports."""

    status: int
    qp_iterations: int
    failures: int            # total QP failures so far
    consecutive_failures: int
    t_linearize: float
    t_condense: float
    t_solve: float
    t_total: float


class NmpcController:
    """The NMPC as a plain numpy controller: PAC (``use_impedance``) or tracking.

    :meth:`control` maps (estimated state, contact force, reference over the horizon)
    to the thrust-rate command, keeping the warm start, the impedance state chi_0 and
    the failure counters.  The Drake blocks in :mod:`apc_drake.control` wrap it.
    """

    def __init__(self, ocp: OcpModel, period: float):
        self.ocp = ocp
        self.period = float(period)
        self.solver = RtiSolver(ocp)
        self.Phi_Ts, self.Gamma_Ts = ocp.impedance_transition(self.period)
        self.reset()

    def reset(self):
        """Forget the warm start, chi and the counters."""
        self.X = None
        self.U = None
        self.chi = np.zeros(6)
        self._chi_force = None   # (chi_0, f) of the previous step, for eq. 6e
        self.failures = 0
        self.consecutive_failures = 0
        self.steps = 0

    # --- the controller's memory as one flat vector (Drake discrete state) -------------
    def memory_size(self) -> int:
        ocp = self.ocp
        return 1 + (ocp.N + 1) * ocp.nx + ocp.N * ocp.nu + 6 + 1 + 6 + 3 + 3

    def get_memory(self) -> np.ndarray:
        """Warm start, chi, eq. 6e data and counters packed into one vector."""
        ocp = self.ocp
        has_warm = self.X is not None
        X_ = self.X if has_warm else np.zeros((ocp.N + 1, ocp.nx))
        U_ = self.U if has_warm else np.zeros((ocp.N, ocp.nu))
        has_cf = self._chi_force is not None
        chi_prev, f_prev = self._chi_force if has_cf else (np.zeros(6), np.zeros(3))
        return np.concatenate([[float(has_warm)], X_.ravel(), U_.ravel(), self.chi,
                               [float(has_cf)], chi_prev, f_prev,
                               [self.failures, self.consecutive_failures, self.steps]])

    def memory_trajectory(self, m: np.ndarray) -> np.ndarray | None:
        """The predicted state trajectory (N+1, nx) held in memory ``m`` (None if empty)."""
        ocp = self.ocp
        if m[0] <= 0.5:
            return None
        return np.asarray(m[1:1 + (ocp.N + 1) * ocp.nx]).reshape(ocp.N + 1, ocp.nx)

    def memory_chi(self, m: np.ndarray) -> np.ndarray:
        """The impedance state chi_0 held in memory ``m``."""
        ocp = self.ocp
        i = 1 + (ocp.N + 1) * ocp.nx + ocp.N * ocp.nu
        return np.asarray(m[i:i + 6])

    def set_memory(self, m: np.ndarray) -> None:
        """Inverse of :meth:`get_memory`."""
        ocp = self.ocp
        m = np.asarray(m, float)
        nX, nU = (ocp.N + 1) * ocp.nx, ocp.N * ocp.nu
        i = 1
        X_ = m[i:i + nX].reshape(ocp.N + 1, ocp.nx)
        i += nX
        U_ = m[i:i + nU].reshape(ocp.N, ocp.nu)
        i += nU
        if m[0] > 0.5:
            self.X, self.U = X_.copy(), U_.copy()
        else:
            self.X = self.U = None
        self.chi = m[i:i + 6].copy()
        i += 6
        self._chi_force = (m[i + 1:i + 7].copy(), m[i + 7:i + 10].copy()) if m[i] > 0.5 else None
        i += 10
        self.failures, self.consecutive_failures, self.steps = (int(v) for v in m[i:i + 3])

    def control(self, x_robot: np.ndarray, refs: np.ndarray):
        """One control step.  ``x_robot`` (22) already holds the measured contact force
        in its f entries; ``refs`` is (N+1, 19).  Returns (u (6), ControlInfo)."""
        ocp = self.ocp
        self.steps += 1
        if self._chi_force is not None and ocp.use_impedance:
            # eq. 6e: chi_0 is what the previous solve predicted for now (its force held)
            chi_prev, f_prev = self._chi_force
            self.chi = self.Phi_Ts @ chi_prev + self.Gamma_Ts @ f_prev
        if not (np.all(np.isfinite(x_robot)) and np.all(np.isfinite(refs))):
            if self.X is not None:
                self.X, self.U = shift(ocp, self.X, self.U, self.period)
            self._chi_force = (self.chi, np.zeros(3)) if ocp.use_impedance else None
            return self._fallback(STATUS_INVALID_INPUT, 0, None)
        x0 = np.asarray(x_robot, float).copy()
        x0[X.q] /= np.linalg.norm(x0[X.q])
        if ocp.use_impedance:
            x0 = np.r_[x0, self.chi]
            self._chi_force = (self.chi.copy(), x0[X.f].copy())
        if self.X is None:
            Xg, Ug = initial_guess(ocp, x0)
        else:
            with np.errstate(all="ignore"):
                Xg, Ug = shift(ocp, self.X, self.U, self.period)
            if not (np.all(np.isfinite(Xg)) and np.all(np.abs(Xg) < DIVERGED)):
                Xg, Ug = initial_guess(ocp, x0)   # the warm start diverged: cold start now
        with np.errstate(all="ignore"):
            res = self.solver.step(x0, refs, Xg, Ug)
        if not res.ok:
            Xg[0] = x0
            self.X, self.U = Xg, Ug
            return self._fallback(STATUS_QP_FAILED, res.qp_iterations, res)
        self.X, self.U = res.X, res.U
        self.consecutive_failures = 0
        return self._command(self.U[0]), ControlInfo(
            STATUS_OK, res.qp_iterations, self.failures, 0, res.t_linearize,
            res.t_condense, res.t_solve, res.t_total)

    def _command(self, u):
        lo, hi = self.ocp.rate_bounds(self.X[0, X.gamma])
        return np.clip(u, lo, hi)

    def _fallback(self, status, iterations, res):
        self.failures += 1
        self.consecutive_failures += 1
        u = np.zeros(self.ocp.nu) if self.X is None else self._command(self.U[0])
        if self.consecutive_failures >= self.ocp.nmpc.max_consecutive_failures:
            self.X = self.U = None  # reset the warm start; chi and the counters stay
            self.consecutive_failures = 0
        timing = ((res.t_linearize, res.t_condense, res.t_solve, res.t_total) if res
                  else (0.0, 0.0, 0.0, 0.0))
        return u, ControlInfo(status, iterations, self.failures, self.consecutive_failures,
                              *timing)

"""Real-time-iteration SQP for the NMPC of eq. 6-8, with the QP on Drake's MathematicalProgram.

One Gauss-Newton QP per control step (RTI), warm-started from the previous solution
shifted by the control period.  Formulation (chosen by measurement, see
``benchmarks/bench_rti.py``): multiple shooting linearized at the warm start, then
*condensed*: the state deviations are eliminated through the linearized dynamics,
leaving the ``N * 6`` thrust-rate deviations ``du`` as the only QP variables.  The QP

    minimize    || l + L du ||^2 + R_u || U + du ||^2
    subject to  gamma_min <= gamma_k + c_k + h sum_{j<k} du_j <= gamma_max   (eq. 6f)
                u_min(gamma_k) <= u_k + du_k <= u_max(gamma_k)                 (eq. 6g)

is solved by :class:`apc_drake.nmpc.qp.CondensedQpSolver`: exactly (dense Cholesky)
when no bound is active, otherwise by OSQP on a persistent ``MathematicalProgram``
preconditioned by the Cholesky factor, with the result verified (and if needed
corrected) by the exact KKT conditions of its active set.  ``R_u``
(``nmpc.input_weight``) is an explicit input cost, a small documented deviation from
eq. 7.  There is no damping of the SQP *step*: RTI takes one QP per control step and
never converges within a step, so a step penalty would lag every applied input.

Failure handling: a QP that fails (iteration limit, infeasible, a Hessian that is not
numerically positive definite, non-finite values) or has a non-finite linearization is
rejected; :class:`NmpcController` then applies the shifted previous solution, counts the
failure and, after ``max_consecutive_failures`` in a row, resets the warm start to a
hover-like guess.  A constrained step whose result fails the KKT verification is
*inaccurate*: its result is applied (it is the best available) but counted separately.
A warm start that has diverged (non-finite, or beyond :data:`DIVERGED`) is replaced by
the cold-start guess at once.  Non-finite state, force or reference inputs are treated
like a failed QP (status ``invalid_input``) instead of raising inside the control loop.
"""

from __future__ import annotations

import dataclasses as dc
import time

import numpy as np

from apc_drake.hexarotor import kernels
from apc_drake.hexarotor.model import X
from apc_drake.nmpc.ocp import OcpModel
from apc_drake.nmpc.qp import CondensedQpSolver, QpStatus

DIVERGED = 1e6
"""A warm start with any entry beyond this magnitude is discarded (cold start)."""

STATUS_OK = 0
STATUS_QP_FAILED = 1
STATUS_INVALID_INPUT = 2
STATUS_QP_INACCURATE = 3
STATUS_NAMES = {STATUS_OK: "ok", STATUS_QP_FAILED: "qp_failed",
                STATUS_INVALID_INPUT: "invalid_input", STATUS_QP_INACCURATE: "qp_inaccurate"}


@dc.dataclass
class QpResult:
    """Outcome of one RTI step."""

    X: np.ndarray              # (N+1, nx) state trajectory after the step
    U: np.ndarray              # (N, 6) thrust-rate trajectory after the step
    qp_status: QpStatus
    qp_iterations: int
    t_linearize: float         # seconds
    t_condense: float
    t_solve: float
    t_total: float

    @property
    def ok(self) -> bool:
        return self.qp_status.ok


class RtiSolver:
    """The condensed QP of one Gauss-Newton RTI step, and the step itself."""

    def __init__(self, ocp: OcpModel):
        self.ocp = ocp
        cfg = ocp.nmpc
        N, nu, h = ocp.N, ocp.nu, ocp.h
        self.nU = N * nu
        if cfg.qp_solver == "osqp":
            settings = {"max_iter": int(cfg.qp_max_iter), "eps_abs": float(cfg.qp_eps_abs),
                        "eps_rel": float(cfg.qp_eps_rel)}
        else:
            settings = {"max_iter": int(cfg.qp_max_iter)}
        self.qp = CondensedQpSolver(N, nu, h, cfg.qp_solver, settings)
        self.input_weight = float(cfg.input_weight)
        self.qp_observer = None
        """When set, a callable that receives every QP of this solver as a dict (``M``,
        ``c``, the bounds, the solution ``du`` and its ``status``) - for tests and
        studies of the QP path; None in normal runs."""

    def _condense(self, x0, Xg, Ug, Fx, A, B, C, r):
        ocp = self.ocp
        S, c, L, l = kernels.condense(np.ascontiguousarray(A), np.ascontiguousarray(B),
                                      np.ascontiguousarray(Fx - Xg[1:]), x0 - Xg[0],
                                      np.ascontiguousarray(C), np.ascontiguousarray(r), ocp.nu)
        # objective || M du + c ||^2: the weighted residuals and the input cost
        s = np.sqrt(self.input_weight)
        M = np.vstack([L, s * np.eye(L.shape[1])])
        c_ls = np.r_[l, s * Ug.reshape(-1)]
        tmin, tmax = ocp.thrust_bounds()
        gam = Xg[1:, X.gamma] + c[1:, X.gamma]
        lo, hi = ocp.rate_bounds(Xg[:-1, X.gamma])
        return (M, c_ls, (tmin - gam).reshape(-1), (tmax - gam).reshape(-1),
                (lo - Ug).reshape(-1), (hi - Ug).reshape(-1), S, c)

    def step(self, x0: np.ndarray, refs: np.ndarray, Xg: np.ndarray, Ug: np.ndarray) -> QpResult:
        """One RTI step from the guess (Xg, Ug) for initial state ``x0`` (nx) and
        references ``refs`` (N+1, 19).  Returns the updated trajectories."""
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
        # --- condensing: dX_k = c_k + S_k du (compiled kernel), QP data
        M, c_ls, lo_t, hi_t, lo_u, hi_u, S, c = self._condense(x0, Xg, Ug, Fx, A, B, C, r)
        t2 = time.perf_counter()
        # --- QP
        sol = self.qp.solve(M, c_ls, lo_t, hi_t, lo_u, hi_u)
        t3 = time.perf_counter()
        if self.qp_observer is not None:
            self.qp_observer(dict(M=M, c=c_ls, lo_t=lo_t, hi_t=hi_t, lo_u=lo_u, hi_u=hi_u,
                                  du=None if sol.du is None else sol.du.copy(),
                                  status=int(sol.status), U=Ug.copy()))
        usable = sol.du is not None and np.all(np.isfinite(sol.du))
        if usable and (sol.status.ok or sol.status == QpStatus.INACCURATE):
            du = sol.du
            Xn = Xg + c + S @ du
            q = Xn[:, X.q]
            Xn[:, X.q] = q / np.linalg.norm(q, axis=1, keepdims=True)
            Un = Ug + du.reshape(N, nu)
        else:
            Xn, Un = Xg, Ug
        t4 = time.perf_counter()
        return QpResult(Xn, Un, sol.status, sol.iterations, t1 - t0, t2 - t1, t3 - t2, t4 - t0)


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

    status: int              # STATUS_* of this step
    qp_status: int           # apc_drake.nmpc.qp.QpStatus of this step's QP (-1: none)
    qp_iterations: int
    failures: int            # total failed steps so far (QP failures and invalid inputs)
    inaccurate: int          # total inaccurate QP solutions so far (applied, but counted)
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
        self.inaccurate = 0
        self.consecutive_failures = 0
        self.steps = 0

    # --- the controller's memory as one flat vector (Drake discrete state) -------------
    def memory_size(self) -> int:
        ocp = self.ocp
        return 1 + (ocp.N + 1) * ocp.nx + ocp.N * ocp.nu + 6 + 1 + 6 + 3 + 4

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
                               [self.failures, self.inaccurate, self.consecutive_failures,
                                self.steps]])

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

    def memory_impedance_at(self, m: np.ndarray, t: float, offset: float) -> np.ndarray:
        """The impedance state the controller predicts for time ``t`` from memory ``m``:
        the chi_0 of its last update, propagated with that update's force held (eq. 5,
        eq. 6e).  At the next update time this is exactly the chi_0 that update will use,
        so a log of it lines up with the plant state (no one-period lag).  ``offset`` is
        the time of the controller's first update."""
        ocp = self.ocp
        i = 1 + (ocp.N + 1) * ocp.nx + ocp.N * ocp.nu + 6
        m = np.asarray(m)
        if m[i] <= 0.5:
            return np.zeros(6)
        chi, f = m[i + 1:i + 7], m[i + 7:i + 10]
        steps = m[i + 10 + 3]
        dt = t - (offset + (steps - 1) * self.period)
        if abs(dt - self.period) <= 1e-9:
            Phi, Gamma = self.Phi_Ts, self.Gamma_Ts
        elif abs(dt) <= 1e-12:
            return np.array(chi)
        else:
            Phi, Gamma = self.ocp.impedance_transition(max(dt, 0.0))
        return Phi @ chi + Gamma @ f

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
        (self.failures, self.inaccurate, self.consecutive_failures,
         self.steps) = (int(v) for v in m[i:i + 4])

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
            return self._fallback(STATUS_INVALID_INPUT, None)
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
        if not (res.ok or res.qp_status == QpStatus.INACCURATE):
            Xg[0] = x0
            self.X, self.U = Xg, Ug
            return self._fallback(STATUS_QP_FAILED, res)
        self.X, self.U = res.X, res.U
        self.consecutive_failures = 0
        status = STATUS_OK
        if not res.ok:
            self.inaccurate += 1
            status = STATUS_QP_INACCURATE
        return self._command(self.U[0]), ControlInfo(
            status, int(res.qp_status), res.qp_iterations, self.failures, self.inaccurate, 0,
            res.t_linearize, res.t_condense, res.t_solve, res.t_total)

    def _command(self, u):
        lo, hi = self.ocp.rate_bounds(self.X[0, X.gamma])
        return np.clip(u, lo, hi)

    def _fallback(self, status, res):
        self.failures += 1
        self.consecutive_failures += 1
        u = np.zeros(self.ocp.nu) if self.X is None else self._command(self.U[0])
        if self.consecutive_failures >= self.ocp.nmpc.max_consecutive_failures:
            self.X = self.U = None  # reset the warm start; chi and the counters stay
            self.consecutive_failures = 0
        timing = ((res.t_linearize, res.t_condense, res.t_solve, res.t_total) if res
                  else (0.0, 0.0, 0.0, 0.0))
        return u, ControlInfo(status, int(res.qp_status) if res else -1,
                              res.qp_iterations if res else 0, self.failures, self.inaccurate,
                              self.consecutive_failures, *timing)

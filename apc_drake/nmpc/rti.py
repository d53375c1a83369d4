"""Real-time-iteration SQP for the NMPC of eq. 6-8.

One Gauss-Newton QP per control step (RTI), warm-started from the previous solution
shifted by the control period.  Formulation (chosen by measurement, see
:mod:`apc_drake.nmpc.qp` and ``benchmarks/bench_rti.py``): multiple shooting linearized
at the warm start, the state deviations kept as variables with the linearized dynamics
as equality constraints,

    minimize    sum_k || W^1/2 (r_k + C_k dx_k) ||^2 + R_u || U_k + du_k ||^2
    subject to  dx_0 = x0 - X_0,  dx_{k+1} = A_k dx_k + B_k du_k + (F(X_k, U_k) - X_{k+1})
                gamma_min <= gamma_{k+1} + dgamma_{k+1} <= gamma_max           (eq. 6f)
                u_min(gamma_k) <= u_k + du_k <= u_max(gamma_k)                 (eq. 6g)

solved exactly by :class:`apc_drake.nmpc.qp.MultipleShootingQpSolver` (a Riccati
recursion, and a primal active-set method when a bound is active).  ``R_u``
(``nmpc.input_weight``) is an explicit input cost, a small documented deviation from
eq. 7.  There is no damping of the SQP *step*: RTI takes one QP per control step and
never converges within a step, so a step penalty would lag every applied input.

Failure handling: a QP that fails (iteration limit, infeasible, a Hessian that is not
numerically positive definite, non-finite values) or has a non-finite linearization is
rejected; :class:`NmpcController` then applies the shifted previous solution, counts the
failure and, after ``max_consecutive_failures`` in a row, resets the warm start to a
hover-like guess.  A constrained step whose result is not verified by the KKT conditions
is *inaccurate*: its result (a point satisfying every bound) is applied but counted
separately.
A warm start that has diverged (non-finite, or beyond :data:`DIVERGED`) is replaced by
the cold-start guess at once.  Non-finite (or beyond :data:`DIVERGED`) state, force or
reference inputs are treated like a failed QP (status ``invalid_input``), and a
linear-algebra error inside a step like a failed QP, instead of raising inside the
control loop.
"""

from __future__ import annotations

import dataclasses as dc
import time

import numpy as np

from apc_drake.nmpc import condensing
from apc_drake.hexarotor.model import X
from apc_drake.nmpc.ocp import OcpModel
from apc_drake.nmpc.qp import MultipleShootingQpSolver, QpStatus

DIVERGED = 1e6
"""A warm start with any entry beyond this magnitude is discarded (cold start)."""

STATUS_OK = 0
STATUS_QP_FAILED = 1
STATUS_INVALID_INPUT = 2
STATUS_QP_INACCURATE = 3
STATUS_DEADLINE_FALLBACK = 4
STATUS_NAMES = {STATUS_OK: "ok", STATUS_QP_FAILED: "qp_failed",
                STATUS_INVALID_INPUT: "invalid_input", STATUS_QP_INACCURATE: "qp_inaccurate",
                STATUS_DEADLINE_FALLBACK: "deadline_fallback"}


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
    working: tuple = ()        # the QP's verified working set (hot start of the next step)
    qp_cond: float = float("nan")  # largest condition number of the QP's stage Hessians

    @property
    def ok(self) -> bool:
        return self.qp_status.ok


class RtiSolver:
    """The multiple-shooting QP of one Gauss-Newton RTI step, and the step itself."""

    def __init__(self, ocp: OcpModel):
        self.ocp = ocp
        cfg = ocp.nmpc
        N, nu = ocp.N, ocp.nu
        self.nU = N * nu
        self.qp = MultipleShootingQpSolver(N, ocp.nx, nu, ocp.h, X.gamma.start,
                                           cfg.input_weight, cfg.qp_max_iter,
                                           exogenous=ocp.exogenous_states(),
                                           ipm_iterations=cfg.qp_interior_iterations)
        self.input_weight = float(cfg.input_weight)
        self._buffers = ocp.jacobian_buffers()
        self._C = ocp.residual_buffer(N + 1)
        rows = ocp.active_rows
        self._rows = np.ascontiguousarray(rows, dtype=np.int64)
        self._sw = np.ascontiguousarray(np.sqrt(ocp.weights[rows]))
        self._Cw = np.zeros((N + 1, rows.size, ocp.nx))
        self._rw = np.zeros((N + 1, rows.size))
        self._gap = np.zeros((N, ocp.nx))
        self._e0 = np.zeros(ocp.nx)
        self._cg = np.zeros((N + 1, nu))
        self._lo = np.zeros(2 * self.nU)
        self._hi = np.zeros(2 * self.nU)
        robot = ocp.robot
        self._constant_rates = not robot.config.rotor_acceleration_limits
        if self._constant_rates:
            lo, hi = ocp.rate_bounds(np.zeros((N, nu)))
            self._rate_lo, self._rate_hi = lo.reshape(-1), hi.reshape(-1)
        self.qp_observer = None
        """When set, a callable that receives every QP of this solver as a dict: its
        condensed form ``M``, ``c`` (objective ``||M du + c||^2``, the state deviations
        eliminated: :func:`apc_drake.nmpc.condensing.condense_into`, computed only for
        the observer), the bounds, the solution ``du`` and its ``status``, the guess's
        inputs ``U`` (copies) - for tests and studies of the QP path; None in normal
        runs."""

    def _qp_data(self, x0, Xg, Ug, Fx, A, r, C):
        """The QP data of the step besides the dynamics: (gaps, e0, Cw, rw, thrusts'
        free response, bounds lo, hi on the stacked input deviations: the thrust rows,
        then the rate rows), by :func:`apc_drake.nmpc.condensing.qp_data_into`.
        Buffers of this solver, valid until the next step."""
        ocp = self.ocp
        tmin, tmax = ocp.thrust_bounds()
        if self._constant_rates:
            rlo, rhi = self._rate_lo, self._rate_hi
        else:
            rlo, rhi = (np.ascontiguousarray(b.reshape(-1))
                        for b in ocp.rate_bounds(Xg[:-1, X.gamma]))
        gap, e0, cg, lo, hi = self._gap, self._e0, self._cg, self._lo, self._hi
        condensing.qp_data_into(A, Fx, Xg, x0, Ug, C, r, self._rows, self._sw, X.gamma.start,
                                float(tmin), float(tmax), rlo, rhi, gap, e0, self._Cw,
                                self._rw, cg, lo, hi)
        return gap, e0, self._Cw, self._rw, cg, lo, hi

    def condensed(self, x0, Xg, Ug, Fx, A, B, C, r):
        """The step's QP in condensed form, (M, c) with objective ``||M du + c||^2``
        (twice the QP's): for the observer and for studies, not used to solve."""
        ocp = self.ocp
        N, nu = ocp.N, ocp.nu
        m = self._rows.size
        n_res = (N + 1) * m
        M = np.zeros((n_res + self.nU, self.nU))
        M[n_res:] = np.sqrt(self.input_weight) * np.eye(self.nU)
        c = np.zeros(n_res + self.nU)
        condensing.condense_into(A, B, Fx, Xg, x0 - Xg[0], C, r, self._rows, self._sw, nu,
                                 np.empty((2, ocp.nx, self.nU)), np.empty((N + 1, ocp.nx)),
                                 M, c)
        c[n_res:] = np.sqrt(self.input_weight) * Ug.reshape(-1)
        return M, c

    def step(self, x0: np.ndarray, refs: np.ndarray, Xg: np.ndarray, Ug: np.ndarray,
             working: tuple = (), deadline: float = np.inf) -> QpResult:
        """One RTI step from the guess (Xg, Ug) for initial state ``x0`` (nx) and
        references ``refs`` (N+1, 19); ``working`` is the QP hot start (the previous
        step's ``QpResult.working``); ``deadline`` (``time.monotonic()``) stops the QP's
        active-set method (``QpStatus.DEADLINE``).  Returns the updated trajectories."""
        ocp = self.ocp
        t0 = time.perf_counter()
        # --- linearization: all shooting nodes at once
        Fx, A, B = ocp.step_and_jacobians(Xg[:-1], Ug, out=self._buffers)
        r, C = ocp.residuals(Xg, refs, jacobian=True, C_out=self._C)
        t1 = time.perf_counter()
        # --- the QP's data: gaps, weighted residual rows, bounds
        gap, e0, Cw, rw, cg, lo, hi = self._qp_data(x0, Xg, Ug, Fx, A, r, C)
        t2 = time.perf_counter()
        # --- QP
        sol = self.qp.solve_stacked(A, B, gap, e0, Cw, rw, Ug, lo, hi, working, cg, deadline)
        t3 = time.perf_counter()
        if self.qp_observer is not None:
            M, c_ls = self.condensed(x0, Xg, Ug, Fx, A, B, C, r)
            n = self.nU
            self.qp_observer(dict(M=M, c=c_ls, lo_t=lo[:n].copy(), hi_t=hi[:n].copy(),
                                  lo_u=lo[n:].copy(), hi_u=hi[n:].copy(),
                                  du=None if sol.du is None else sol.du.copy(),
                                  status=int(sol.status), U=Ug.copy(), path=sol.path,
                                  iterations=sol.iterations, cond=sol.cond,
                                  A=A.copy(), B=B.copy(), gap=gap.copy(), e0=e0.copy(),
                                  Cw=Cw.copy(), rw=rw.copy(), cg=cg.copy(),
                                  working=tuple(working), t_solve=t3 - t2))
        du = sol.du
        if du is not None and (sol.status.ok or sol.status in (QpStatus.INACCURATE,
                                                               QpStatus.DEADLINE)) \
                and np.isfinite(du).all():
            Xn = np.empty_like(Xg)
            Un = np.empty_like(Ug)
            condensing.forward_update(A, B, Fx, Xg, Ug, e0, du, X.q.start, Xn, Un)
        else:
            Xn, Un = Xg, Ug
        t4 = time.perf_counter()
        return QpResult(Xn, Un, sol.status, sol.iterations, t1 - t0, t2 - t1, t3 - t2, t4 - t0,
                        sol.working, sol.cond)


def shift(ocp: OcpModel, Xs: np.ndarray, Us: np.ndarray, dt: float):
    """The trajectory advanced by ``dt`` (< h): interpolate nodes, extend the last one
    by one shooting interval (compiled: :func:`apc_drake.nmpc.condensing.shift_into`)."""
    Xsh = np.empty(Xs.shape)
    Ush = np.empty(Us.shape)
    stepped = ocp.step(Xs[-1:], Us[-1:])[0]
    condensing.shift_into(Xs, Us, dt / ocp.h, stepped, X.q.start, Xsh, Ush)
    return Xsh, Ush


def feasible_shift(ocp: OcpModel, Xs: np.ndarray, Us: np.ndarray, dt: float,
                   x0: np.ndarray):
    """The deadline fallback: the previous solution shifted by ``dt`` (:func:`shift`),
    made feasible from the current state ``x0``.  Its inputs are clipped, node by node,
    to the thrust-rate bounds (eq. 6g) and to the rates that keep the thrusts within
    their bounds (eq. 6f; the thrust is linear in the input, ``gamma+ = gamma + h u``),
    and the trajectory is rolled out from ``x0`` through the prediction model, so it
    satisfies the dynamics, x_0 = x0 and every bound.  Returns (X (N+1, nx), U (N, 6))."""
    Xsh, Ush = shift(ocp, Xs, Us, dt)
    h = ocp.h
    tmin, tmax = ocp.thrust_bounds()
    # the thrusts first: they follow the inputs alone (eq. 3, exact in RK4)
    U_ = np.empty_like(Ush)
    gamma = np.array(x0[X.gamma], float)
    for k in range(ocp.N):
        lo, hi = ocp.rate_bounds(gamma[None, :])
        lo = np.maximum(lo[0], (tmin - gamma) / h)
        hi = np.minimum(hi[0], (tmax - gamma) / h)
        U_[k] = np.clip(Ush[k], lo, np.maximum(lo, hi))
        gamma = np.clip(gamma + h * U_[k], tmin, tmax)
    X_ = np.empty_like(Xsh)
    ocp.model.rollout(np.ascontiguousarray(x0, dtype=float), U_, h, ocp.params, X_)
    # the RK4 thrust update is exact; clip its rounding so the bounds hold exactly
    X_[:, X.gamma] = np.clip(X_[:, X.gamma], tmin, tmax)
    return X_, U_


def initial_guess(ocp: OcpModel, x0: np.ndarray):
    """A cold-start guess: the state held at x0 (velocities zeroed), zero thrust rates."""
    Xs = np.tile(x0, (ocp.N + 1, 1))
    Us = np.zeros((ocp.N, ocp.nu))
    return Xs, Us


@dc.dataclass(frozen=True)
class NmpcMemory:
    """Everything the controller carries from one step to the next, as one immutable
    value (held in the Drake Context as abstract state; never changed in place).

    ``X``, ``U``: the warm start (None before the first step or after a reset);
    ``chi``: chi_0 of the last step; ``chi_force``: (chi_0, f) of the last step for
    eq. 6e; ``working``: the last QP's verified working set (hot start); ``command``:
    the last thrust-rate command; the last step's ``status``, ``qp_status``,
    ``qp_iterations``; running counts of ``failures`` (failed steps: QP failures and
    invalid inputs) and ``inaccurate`` QP solutions; ``consecutive_failures``; ``steps``;
    ``qp_cond``: the largest condition number of the last QP's stage Hessians (see
    :class:`apc_drake.nmpc.qp.QpSolution`); ``deadline_fallbacks``: the
    running count of steps whose late result was replaced by the deadline fallback
    (``nmpc.deadline_fallback``); ``previous_command`` and ``delay``: with
    ``nmpc.solve_time_as_delay``, the command that stays applied for ``delay`` s after
    the update (the measured step time; wall-clock, so only with that option does the
    Context hold a machine-dependent value).
    """

    X: np.ndarray | None
    U: np.ndarray | None
    chi: np.ndarray
    chi_force: tuple | None
    working: tuple
    command: np.ndarray
    status: int
    qp_status: int
    qp_iterations: int
    failures: int
    inaccurate: int
    consecutive_failures: int
    steps: int
    qp_cond: float = float("nan")
    deadline_fallbacks: int = 0
    previous_command: np.ndarray | None = None
    delay: float = 0.0

    def __post_init__(self):
        for name in ("X", "U", "chi", "command", "previous_command"):
            value = getattr(self, name)
            if value is not None:
                value.setflags(write=False)      # immutable, so it can be shared

    def __deepcopy__(self, memo):
        # Drake copies abstract state when it copies a Context; this value never changes
        # after construction (frozen fields, read-only arrays), so sharing it is a copy
        return self


@dc.dataclass(frozen=True)
class ControlInfo:
    """What one control step reports besides the new memory: wall-clock timings (s),
    which are kept out of the Context so that it stays deterministic.  ``t_step`` is the
    whole step (shift, RTI step, bookkeeping, fallback), the time the deadline
    (``nmpc.step_budget``, default the control period) applies to; ``over_budget`` says
    whether it was exceeded."""

    t_linearize: float
    t_condense: float
    t_solve: float
    t_total: float
    t_step: float = 0.0
    over_budget: bool = False


class NmpcController:
    """The NMPC as a pure function: PAC (``use_impedance``) or tracking.

    :meth:`control` maps (memory, robot state with the measured contact force,
    reference over the horizon) to (thrust-rate command, new memory, timings); the
    controller object holds only constants (the OCP, the QP workspace) and no state, so
    a Drake Context (which holds the :class:`NmpcMemory`) fully determines it.
    """

    def __init__(self, ocp: OcpModel, period: float):
        self.ocp = ocp
        self.period = float(period)
        self.solver = RtiSolver(ocp)
        self.Phi_Ts, self.Gamma_Ts = ocp.impedance_transition(self.period)
        cfg = ocp.nmpc
        self.budget = self.period if cfg.step_budget is None else float(cfg.step_budget)
        """The deadline of every step (s): ``nmpc.step_budget``, or the control period."""
        self.deadline_fallback = bool(cfg.deadline_fallback)
        self.reserve = float(cfg.deadline_reserve)
        """The end of the budget kept for the work after the QP (s,
        ``nmpc.deadline_reserve``)."""
        self.solve_time_as_delay = bool(cfg.solve_time_as_delay)
        self.clock = time.perf_counter
        """The wall clock the deadline is measured with (tests may replace it)."""

    def initial_memory(self) -> NmpcMemory:
        """The memory before the first step: no warm start, chi = 0, zero counts."""
        return NmpcMemory(X=None, U=None, chi=np.zeros(6), chi_force=None, working=(),
                          command=np.zeros(self.ocp.nu), status=STATUS_OK, qp_status=-1,
                          qp_iterations=0, failures=0, inaccurate=0, consecutive_failures=0,
                          steps=0)

    def impedance_at(self, m: NmpcMemory, t: float, offset: float) -> np.ndarray:
        """The impedance state the controller predicts for time ``t``: the chi_0 of its
        last update (made at ``offset + (steps - 1) * period``), propagated with that
        update's force held (eq. 5, eq. 6e).  At the next update time this is exactly the
        chi_0 that update will use, so a log of it lines up with the plant state."""
        if m.chi_force is None:
            return np.array(m.chi)
        chi, f = m.chi_force
        dt = t - (offset + (m.steps - 1) * self.period)
        if abs(dt - self.period) <= 1e-9:
            Phi, Gamma = self.Phi_Ts, self.Gamma_Ts
        elif abs(dt) <= 1e-12:
            return np.array(chi)
        else:
            Phi, Gamma = self.ocp.impedance_transition(max(dt, 0.0))
        return Phi @ chi + Gamma @ f

    def control(self, m: NmpcMemory, x_robot: np.ndarray, refs: np.ndarray):
        """One control step.  ``x_robot`` (22) holds the measured contact force in its f
        entries; ``refs`` is (N+1, 19).  Returns (u (6), new memory, ControlInfo).

        Deadline: the step's wall-clock time is measured against :attr:`budget`.  With
        ``nmpc.deadline_fallback`` the QP (its interior-point stage or its active-set
        method) is stopped when one more iteration would end later than ``budget -
        nmpc.deadline_reserve`` after the step's start, so that the step ends in time:
        the step applies the QP's last point (it satisfies every bound; the active-set
        method's costs no more than the point it started from) and its working
        set starts the next step's QP, so the work goes on where it stopped; status
        ``deadline_fallback``, counted in ``deadline_fallbacks``.  A step over its
        budget for another reason has its late result discarded and the *deadline
        fallback* applied: the previous solution shifted by one period and
        made feasible from the current state (:func:`feasible_shift`; zero thrust
        rates, which hold the thrusts, before the first solution), status
        ``deadline_fallback``, counted in ``deadline_fallbacks``; the impedance state
        (eq. 6e) advances as in any step.  With ``nmpc.solve_time_as_delay`` the new
        command acts ``min(step time, period)`` after the update (the budget, for a
        fallback: the instant the deadline passes), the previous one until then."""
        t_start = self.clock()
        # the QP reads the machine's monotonic clock; a clock a test injects decides alone
        deadline = (time.monotonic() + self.budget - self.reserve
                    if self.deadline_fallback and self.clock is time.perf_counter else np.inf)
        u, new, info = self._control(m, x_robot, refs, deadline)
        t_step = self.clock() - t_start
        over = t_step > self.budget
        stopped = new.qp_status == int(QpStatus.DEADLINE)
        if over and not stopped and self.deadline_fallback \
                and new.status in (STATUS_OK, STATUS_QP_INACCURATE):
            # (a failed step has applied the shifted previous solution already)
            u, new = self._deadline_fallback(m, new, x_robot)
            delay = min(self.budget, self.period)
        else:
            delay = min(t_step, self.period)
        if self.solve_time_as_delay:
            new = dc.replace(new, previous_command=m.command, delay=delay)
        return u, new, ControlInfo(info.t_linearize, info.t_condense, info.t_solve,
                                   info.t_total, t_step, over)

    def _deadline_fallback(self, m: NmpcMemory, late: NmpcMemory, x_robot):
        """The fallback of a step over its deadline (see :meth:`control`): ``late`` is
        the step's own (discarded) result, of which only the impedance state and the
        step count are kept."""
        ocp = self.ocp
        if m.X is None or not np.all(np.isfinite(x_robot)):
            X_ = U_ = None
            u = np.zeros(ocp.nu)
        else:
            x0 = np.array(x_robot, float)
            x0[X.q] /= np.sqrt(x0[X.q] @ x0[X.q])
            if ocp.use_impedance:
                x0 = np.concatenate((x0, late.chi))
            X_, U_ = feasible_shift(ocp, m.X, m.U, self.period, x0)
            u = self._command(X_, U_)
        new = dc.replace(late, X=X_, U=U_, working=m.working, command=u,
                         status=STATUS_DEADLINE_FALLBACK, qp_status=-1, qp_iterations=0,
                         failures=m.failures, inaccurate=m.inaccurate,
                         consecutive_failures=m.consecutive_failures,
                         deadline_fallbacks=m.deadline_fallbacks + 1)
        return u, new

    def command_at(self, m: NmpcMemory, t: float, offset: float) -> np.ndarray:
        """The command acting at time ``t``: with ``nmpc.solve_time_as_delay`` the
        previous command until ``delay`` s after the last update (made at ``offset +
        (steps - 1) * period``), the new one from then on; otherwise the last command."""
        if m.previous_command is None or m.steps == 0:
            return m.command
        t_update = offset + (m.steps - 1) * self.period
        return m.previous_command if t < t_update + m.delay - 1e-12 else m.command

    def _control(self, m: NmpcMemory, x_robot: np.ndarray, refs: np.ndarray,
                 deadline: float = np.inf):
        ocp = self.ocp
        steps = m.steps + 1
        chi = m.chi
        if m.chi_force is not None and ocp.use_impedance:
            # eq. 6e: chi_0 is what the previous solve predicted for now (its force held)
            chi_prev, f_prev = m.chi_force
            chi = self.Phi_Ts @ chi_prev + self.Gamma_Ts @ f_prev
        if not (np.abs(x_robot).max() < DIVERGED and np.isfinite(refs).all()):
            X_, U_ = (None, None) if m.X is None else shift(ocp, m.X, m.U, self.period)
            chi_force = (chi, np.zeros(3)) if ocp.use_impedance else None
            return self._fallback(m, STATUS_INVALID_INPUT, None, X_, U_, chi, chi_force, steps)
        x0 = np.array(x_robot, float)
        q = x0[X.q]
        q /= np.sqrt(q @ q)
        chi_force = None
        if ocp.use_impedance:
            x0 = np.concatenate((x0, chi))
            chi_force = (chi.copy(), x0[X.f].copy())
        with np.errstate(all="ignore"):
            if m.X is None:
                Xg, Ug = initial_guess(ocp, x0)
            else:
                Xg, Ug = shift(ocp, m.X, m.U, self.period)
                if not np.abs(Xg).max() < DIVERGED:     # also False for NaN
                    Xg, Ug = initial_guess(ocp, x0)   # the warm start diverged: cold start now
            try:
                res = self.solver.step(x0, refs, Xg, Ug, m.working, deadline)
            except (np.linalg.LinAlgError, FloatingPointError, ValueError,
                    ZeroDivisionError):
                # numbers the checks let through (a state that is finite but absurd)
                # that break a factorization: a failed step, not an exception in the loop
                X_, U_ = (None, None) if m.X is None else shift(ocp, m.X, m.U, self.period)
                return self._fallback(m, STATUS_QP_FAILED, None, X_, U_, chi, chi_force,
                                      steps)
        if not (res.ok or res.qp_status in (QpStatus.INACCURATE, QpStatus.DEADLINE)):
            Xg[0] = x0
            return self._fallback(m, STATUS_QP_FAILED, res, Xg, Ug, chi, chi_force, steps)
        status, inaccurate, fallbacks = STATUS_OK, m.inaccurate, m.deadline_fallbacks
        if res.qp_status == QpStatus.DEADLINE:
            # the deadline fallback of a QP stopped in time: its last (feasible) point
            status, fallbacks = STATUS_DEADLINE_FALLBACK, m.deadline_fallbacks + 1
        elif not res.ok:
            status, inaccurate = STATUS_QP_INACCURATE, m.inaccurate + 1
        u = self._command(res.X, res.U)
        new = NmpcMemory(X=res.X, U=res.U, chi=chi, chi_force=chi_force, working=res.working,
                         command=u, status=status, qp_status=int(res.qp_status),
                         qp_iterations=res.qp_iterations, failures=m.failures,
                         inaccurate=inaccurate, consecutive_failures=0, steps=steps,
                         qp_cond=float(res.qp_cond),
                         deadline_fallbacks=fallbacks)
        return u, new, ControlInfo(res.t_linearize, res.t_condense, res.t_solve, res.t_total)

    def _command(self, Xs, Us):
        solver = self.solver
        if solver._constant_rates:
            lo, hi = solver._rate_lo[:self.ocp.nu], solver._rate_hi[:self.ocp.nu]
        else:
            lo, hi = self.ocp.rate_bounds(Xs[0, X.gamma])
        return np.minimum(np.maximum(Us[0], lo), hi)     # np.clip's values, in a third of its time

    def _fallback(self, m, status, res, X_, U_, chi, chi_force, steps):
        """A failed step: the shifted previous solution's first input (zero without a
        warm start), counted; the warm start is reset after too many in a row."""
        consecutive = m.consecutive_failures + 1
        u = np.zeros(self.ocp.nu) if X_ is None else self._command(X_, U_)
        if consecutive >= self.ocp.nmpc.max_consecutive_failures:
            X_ = U_ = None      # reset the warm start; chi and the counts stay
            consecutive = 0
        new = NmpcMemory(X=X_, U=U_, chi=chi, chi_force=chi_force, working=(), command=u,
                         status=status, qp_status=int(res.qp_status) if res else -1,
                         qp_iterations=res.qp_iterations if res else 0,
                         failures=m.failures + 1, inaccurate=m.inaccurate,
                         consecutive_failures=consecutive, steps=steps,
                         qp_cond=float(res.qp_cond) if res else float("nan"),
                         deadline_fallbacks=m.deadline_fallbacks)
        timing = ((res.t_linearize, res.t_condense, res.t_solve, res.t_total) if res
                  else (0.0, 0.0, 0.0, 0.0))
        return u, new, ControlInfo(*timing)

"""The condensed RTI QP and how it is solved exactly enough on every control step.

The QP of one RTI step (see :mod:`apc_drake.nmpc.rti`) has the form

    minimize    1/2 du' H du + g' du
    subject to  lo_t <= A_t du <= hi_t      (thrust bounds at the nodes, eq. 6f)
                lo_u <=     du <= hi_u      (thrust-rate bounds, eq. 6g)

with ``H`` dense, symmetric positive definite and badly conditioned (eigenvalues from
about 1e-4 to 3e7: the last thrust rates of the horizon barely move the cost, while the
attitude weight makes others very stiff).  A first-order method's relative stopping
test does not resolve the weak directions, and the applied first input ``du_0`` lies
almost entirely in them, so "solved" is not the same as "accurate" here.

How a step is solved (measured in ``benchmarks/bench_rti.py`` and
``tests/test_qp_accuracy.py``):

1. **Unconstrained path.**  The Cholesky factor ``H = R' R``, computed stably as the
   QR factorization of the least-squares matrix (see :meth:`CondensedQpSolver.solve`),
   gives the exact unconstrained minimizer.  If it satisfies every bound, it *is* the solution of the QP
   (the KKT conditions hold with zero multipliers).  This is the common case in free
   flight.
2. **Constrained path.**  Otherwise OSQP solves the QP on a persistent Drake
   ``MathematicalProgram`` (``UpdateCoefficients`` / ``set_bounds`` every step).  On
   these QPs OSQP's iterate identifies most of the active set but not the applied
   ``du_0`` (measured: about 100 % relative error in ``du_0`` even when OSQP reports
   "solved"), so its result is *polished*: the equality-constrained QP on OSQP's
   active set is solved exactly with the Cholesky factor and accepted when the KKT
   conditions hold (every bound satisfied, every multiplier of the right sign).  When
   OSQP's active set is not exactly right, a primal active-set refinement (Nocedal &
   Wright, Alg. 16.3) starts from OSQP's point made feasible and corrects the working
   set one constraint at a time until the KKT conditions hold.
3. **Beyond double precision.**  At a wall impact the held impact force makes the
   prediction's pitch mode grow about 1e7-fold over the horizon, and cond(M) reaches
   1e10-6e11; double precision then cannot tell the sign of the smallest multipliers.
   A working-set check that fails there is decided again with the subproblem refined
   in extended precision (:func:`_refine_extended`; where ``np.longdouble`` is plain
   double such steps stay "inaccurate").  ``tests/test_qp_accuracy.py`` checks these
   QPs against 40-digit solutions.

Every solve reports a :class:`QpStatus`; "inaccurate" (OSQP's own "solved inaccurate",
or a result that fails the KKT verification), "iteration limit", "infeasible" and
"non-finite" are never reported as success.
"""

from __future__ import annotations

import dataclasses as dc
import enum

import numpy as np
import scipy.linalg
import scipy.linalg.blas
import scipy.linalg.lapack
from pydrake.solvers import (ClarabelSolver, MathematicalProgram, OsqpSolver, SolutionResult,
                             SolverOptions)

from apc_drake.nmpc import active_set

FAST_PATH_MAX_RATIO = 1e6
"""Largest ratio of the Cholesky factor's diagonal entries for the fast factorization
(see :meth:`CondensedQpSolver._factor`); beyond it, QR."""
REFINEMENT_STEPS = 2
"""Most refinement steps of the semi-normal equations on the fast path: each multiplies
the error by about cond(M)^2 eps, below 1e-2 on the fast path; they stop once a step
changes the solution by less than 1e-7 relative (one step on the recorded QPs, which
then agree with QR to 1e-7)."""
MAX_ACTIVE_SET_ITERATIONS = 1000
"""Iterations of the compiled active-set method per round."""

EXTENDED = np.finfo(np.longdouble).eps < np.finfo(np.float64).eps
"""Whether ``np.longdouble`` is wider than double (80-bit x87 on x86-64 Linux and
Intel macOS, 128-bit on aarch64 Linux; plain double on Windows and Apple silicon, where
the extended-precision refinement below is skipped and such steps stay "inaccurate")."""
EXTENDED_PRECISION_COND = 1e5
"""A working-set subproblem whose least-squares matrix is conditioned beyond this, and
whose double-precision verification fails, is refined in extended precision (see
:meth:`CondensedQpSolver._verified_eqp`)."""
EXTENDED_REFINEMENT_STEPS = 8
"""Most refinement steps in extended precision (see :func:`_refine_extended`)."""
EXTENDED_SETTLED = 1e-10
"""Largest last correction, relative to the solution, of a refinement that succeeds."""

PRIMAL_TOL = 1e-8
"""Allowed bound violation of an accepted solution (N or N/s)."""
DUAL_TOL = 1e-9
"""Allowed wrong-sign multiplier, relative to the largest multiplier (or 1)."""


class QpStatus(enum.IntEnum):
    """Outcome of one QP solve (the values appear on the ``solver_status`` port)."""

    OK_UNCONSTRAINED = 0
    """No bound active: the exact Cholesky solution."""
    OK_CONSTRAINED = 1
    """Bounds active: OSQP's solution, verified (and if needed corrected) by the KKT
    conditions of its active set."""
    INACCURATE = 2
    """A solution came back but it does not satisfy the KKT conditions to tolerance."""
    ITERATION_LIMIT = 3
    INFEASIBLE = 4
    NOT_CONVEX = 5
    """H is numerically singular (only possible with ``nmpc.input_weight: 0``)."""
    NON_FINITE = 6

    @property
    def ok(self) -> bool:
        return self in (QpStatus.OK_UNCONSTRAINED, QpStatus.OK_CONSTRAINED)


@dc.dataclass
class QpSolution:
    du: np.ndarray | None
    status: QpStatus
    iterations: int = 0
    """OSQP iterations (0 on the unconstrained path)."""
    corrections: int = 0
    """Iterations of the active-set refinement after OSQP (0: OSQP's active set was right)."""
    working: tuple = ()
    """The verified working set, pairs ``(row, side)``: the next step's hot start."""
    cond: float = float("nan")
    """The condition number of the least-squares matrix ``M`` (the square root of that
    of the Hessian): LAPACK's estimate (``dtrcon``) of the 1-norm condition number of
    its triangular factor ``R``, within a factor of ``n`` of the 2-norm one; inf when
    ``H`` is numerically singular, nan when the QP was not factorized."""


BACKENDS = {"osqp": OsqpSolver, "clarabel": ClarabelSolver}
"""Drake solvers for the constrained steps, by ``nmpc.qp_solver`` name."""

_OSQP_DEFAULTS = {"eps_abs": 1e-4, "eps_rel": 1e-4, "max_iter": 25, "polishing": 0,
                  "verbose": 0, "check_termination": 5}
_CLARABEL_DEFAULTS = {"max_iter": 200, "tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9,
                      "tol_feas": 1e-9}


class CondensedQpSolver:
    """Solves the condensed QP of one RTI step; built once, updated every step.

    The thrust rows are ``A_t = h kron(tril(ones(N, N)), I_nu)`` for ``N`` shooting
    intervals of length ``h`` and ``nu`` inputs; ``backend`` names the
    Drake solver of the constrained steps (:data:`BACKENDS`); ``settings`` are its
    options (for OSQP ``eps_abs``, ``eps_rel``, ``max_iter``, ``polishing``, ...).
    """

    def __init__(self, num_intervals: int, num_inputs: int, interval: float,
                 backend: str = "osqp", settings: dict | None = None):
        N, nu, h = int(num_intervals), int(num_inputs), float(interval)
        self.nu, self.h = nu, h
        # thrust at node k = 1..N: h * sum_{j<k} du_j per rotor (eq. 3, exact)
        self.A_t = h * np.kron(np.tril(np.ones((N, N))), np.eye(nu))
        m, n = self.A_t.shape
        self.n, self.m_t = n, m
        # all inequality rows stacked: [A_t; I]
        self.A = np.vstack([self.A_t, np.eye(n)])
        self._identity = np.asfortranarray(np.eye(n))
        self.prog = MathematicalProgram()
        self.du = self.prog.NewContinuousVariables(n, "du")
        self._cost = self.prog.AddQuadraticCost(np.eye(n), np.zeros(n), self.du, is_convex=True)
        self._thrust = self.prog.AddLinearConstraint(self.A_t, -np.inf * np.ones(m),
                                                     np.inf * np.ones(m), self.du)
        self._rate = self.prog.AddBoundingBoxConstraint(-np.inf * np.ones(n),
                                                        np.inf * np.ones(n), self.du)
        self._guess = np.zeros(n)
        if backend not in BACKENDS:
            raise ValueError(f"nmpc.qp_solver: unknown QP back-end {backend!r}; choose one "
                             f"of {sorted(BACKENDS)}")
        self.backend = backend
        self.solver = BACKENDS[backend]()
        if not self.solver.available() or not self.solver.enabled():
            raise RuntimeError(f"nmpc.qp_solver: {backend!r} is not available in this Drake")
        self.options = SolverOptions()
        values = dict(_OSQP_DEFAULTS if backend == "osqp" else _CLARABEL_DEFAULTS)
        values.update(settings or {})
        sid = self.solver.solver_id()
        for key, value in values.items():
            self.options.SetOption(sid, key, value)
        self.stats = {"unconstrained": 0, "hot_start": 0, "active_set": 0, "failed": 0,
                      "backend_not_solved": 0, "stable_refinement": 0, "fast_factor": 0,
                      "extended_precision": 0, "not_dropped": 0}
        """Counts of solves by path: ``unconstrained`` (exact Cholesky), ``hot_start``
        (the previous working set verified), ``active_set`` (OSQP, then the verified
        active-set refinement), ``failed`` (any status that is not ok);
        ``backend_not_solved``: constrained steps where OSQP (or the chosen back-end) did not report
        "solved" (iteration cap, "solved inaccurate", ...) before the refinement;
        ``extended_precision``: working-set subproblems decided in extended precision
        (see :func:`_refine_extended`); ``not_dropped``: drops the stable active-set
        method took back because the step crossed the dropped bound."""

    # ------------------------------------------------------------------ public
    def solve(self, M, c, lo_t, hi_t, lo_u, hi_u, working=(), identity_tail: float | None = None
              ) -> QpSolution:
        """Solve the QP with objective ``||M du + c||^2`` (so ``H = M'M``, ``g = M'c``)
        and the bounds ``lo_t <= A_t du <= hi_t``, ``lo_u <= du <= hi_u``.

        ``working`` is the hot start: the ``QpSolution.working`` of the previous step's
        QP (pairs ``(row, side)``, side +1 upper, -1 lower).  ``identity_tail = s`` says
        that the last n rows of ``M`` are ``s I`` (the input cost; saves work).  The solver keeps no memory
        between calls (the controller does), so the same data give the same result.

        The Hessian is never formed for the exact paths: a QR factorization of
        ``[M | c]`` gives the Cholesky factor ``R`` of ``H`` and ``R^-T g`` directly,
        with the condition number of ``M`` (the square root of that of ``H``), so the
        solve stays accurate where ``M'M`` would lose half the digits (measured: at a
        wall impact ``cond(H)`` exceeds 1e20 and ``M'M`` is not numerically positive
        definite).  Never raises on numerical trouble: the status says what happened."""
        lo = np.concatenate((lo_t, lo_u))
        hi = np.concatenate((hi_t, hi_u))
        if not (lo <= hi + PRIMAL_TOL).all():      # crossed bounds, or NaN
            self.stats["failed"] += 1
            return QpSolution(None, QpStatus.INFEASIBLE)
        with np.errstate(all="ignore"):
            R, gt, du, fast = self._factor(M, c, identity_tail=identity_tail)
        if du is not None and not np.isfinite(du).all():
            # non-finite data (a NaN in M or c spreads to the solution)
            self.stats["failed"] += 1
            return QpSolution(None, QpStatus.NON_FINITE)
        if du is None:
            if not (np.all(np.isfinite(M)) and np.all(np.isfinite(c))):
                self.stats["failed"] += 1
                return QpSolution(None, QpStatus.NON_FINITE)
            self.stats["failed"] += 1
            return QpSolution(None, QpStatus.NOT_CONVEX, cond=float("inf"))
        sol = self._solve_factored(R, gt, du, fast, M, c, lo, hi, lo_t, hi_t, lo_u, hi_u,
                                   working)
        sol.cond = condition_number(R)
        return sol

    def _solve_factored(self, R, gt, du, fast, M, c, lo, hi, lo_t, hi_t, lo_u, hi_u,
                        working) -> QpSolution:
        """:meth:`solve` from the factorization on: paths 1-3 of the module docstring."""
        # 1. the exact unconstrained minimizer
        self._unconstrained = du
        Adu = self.A @ du
        if ((Adu >= lo - PRIMAL_TOL) & (Adu <= hi + PRIMAL_TOL)).all():
            self.stats["unconstrained"] += 1
            return QpSolution(du, QpStatus.OK_UNCONSTRAINED)
        # 2. hot start: the working set of the previous constrained step, solved exactly
        self._M, self._c, self._lo, self._hi = M, c, lo, hi
        if fast:                   # gt = R^-T g, needed from here on
            gt = scipy.linalg.lapack.dtrtrs(R, gt, lower=0, trans=1)[0]
        previous = dict(working)
        if previous:
            if fast:
                # well conditioned: the subproblem in z = R du with the Cholesky factor
                du, lam = _eqp_zspace(R, gt, self.A, lo, hi, previous)
                if du is not None and self._kkt_signs(du, previous, lam):
                    self.stats["hot_start"] += 1
                    return QpSolution(du, QpStatus.OK_CONSTRAINED, 0, 0, _pairs(previous))
            # (in double precision only: a hot start that fails is usually a working set
            # that has changed, and the path below decides hard QPs in extended)
            du, _, verdict = self._verified_eqp(previous, extended=False)
            if verdict == _VERIFIED:
                self.stats["hot_start"] += 1
                return QpSolution(du, QpStatus.OK_CONSTRAINED, 0, 0, _pairs(previous))
        if fast:               # the constrained path works with the QR factor
            R, gt, _, _ = self._qr(M, c)
            if R is None:
                self.stats["failed"] += 1
                return QpSolution(None, QpStatus.NOT_CONVEX)
        # 3. OSQP on the persistent program
        self._cost.evaluator().UpdateCoefficients(R.T @ R, R.T @ gt, 0.0, is_convex=True)
        self._thrust.evaluator().set_bounds(lo_t, hi_t)
        self._rate.evaluator().set_bounds(lo_u, hi_u)
        result = self.solver.Solve(self.prog, self._guess, self.options)
        iterations = _iterations(result)
        outcome = result.get_solution_result()
        if outcome in (SolutionResult.kInfeasibleConstraints, SolutionResult.kUnbounded,
                       SolutionResult.kInfeasibleOrUnbounded, SolutionResult.kDualInfeasible):
            self.stats["failed"] += 1
            return QpSolution(None, QpStatus.INFEASIBLE, iterations)
        if outcome != SolutionResult.kSolutionFound or _inaccurate(result):
            # an iteration cap or "solved inaccurate": the iterate is only a starting
            # point for the refinement below, which decides whether the step is accurate
            self.stats["backend_not_solved"] += 1
        du_osqp = result.GetSolution(self.du)
        # OSQP's sign convention (y > 0 on an active upper bound) is minus Drake's
        y = -np.r_[result.GetDualSolution(self._thrust), result.GetDualSolution(self._rate)]
        if not (np.all(np.isfinite(du_osqp)) and np.all(np.isfinite(y))):
            self.stats["failed"] += 1
            return QpSolution(None, QpStatus.NON_FINITE, iterations)
        # 4. the exact refinement of OSQP's point
        sol = self._refine(R, gt, du_osqp, y, iterations, previous)
        self.stats["active_set" if sol.status.ok else "failed"] += 1
        return sol

    def _factor(self, M, c, fast: bool = True, identity_tail: float | None = None):
        """(R, gt, du, fast): the Cholesky factor ``R`` of ``H = M'M``, ``gt = R^-T M'c``
        (on the fast path ``g = M'c`` itself: the caller applies ``R^-T`` when it needs
        it), the unconstrained minimizer, and whether the fast path gave them; du is None
        if H is numerically singular.

        Fast path: ``H`` by a symmetric rank-k update and its Cholesky factorization, the
        minimizer by the semi-normal equations with :data:`REFINEMENT_STEPS` steps of
        refinement on ``M`` (measured on recorded QPs: within 1e-7 of the QR solution at
        a fifth of its cost).  When the factor's diagonal spans more than :data:`FAST_PATH_MAX_RATIO`
        (cond(M) near 1e7 and above, as at a wall impact) or the factorization fails,
        the QR factorization of ``[M | c]`` is used instead; so is it for the factor a
        constrained step needs."""
        n = self.n
        if not fast:
            return self._qr(M, c)
        # H = M'M; when the last n rows of M are s * I (the input cost), s^2 I is cheaper
        # (M' is Fortran-ordered when M is C-ordered: BLAS reads it without a copy)
        if identity_tail is not None:
            H = scipy.linalg.blas.dsyrk(1.0, M[:-n].T, beta=identity_tail ** 2,
                                        c=self._identity, trans=0, lower=0)
        else:
            H = scipy.linalg.blas.dsyrk(1.0, M.T, trans=0, lower=0)
        Rc, info = scipy.linalg.lapack.dpotrf(H, lower=0, clean=1)
        if info == 0:
            d = Rc.diagonal()            # positive when dpotrf succeeds
            dmin = d.min()
            if dmin > 0.0 and d.max() <= FAST_PATH_MAX_RATIO * dmin:
                g = M.T @ c
                du = -scipy.linalg.lapack.dpotrs(Rc, g, lower=0)[0]
                for _ in range(REFINEMENT_STEPS):
                    step = scipy.linalg.lapack.dpotrs(Rc, M.T @ (M @ du + c), lower=0)[0]
                    du = du - step
                    if np.abs(step).max() <= 1e-7 * max(1.0, np.abs(du).max()):
                        break
                self.stats["fast_factor"] += 1
                return Rc, g, du, True
        return self._qr(M, c)

    def _qr(self, M, c):
        n = self.n
        Raug = scipy.linalg.qr(np.column_stack([M, c]), mode="r", check_finite=False)[0]
        R = np.ascontiguousarray(Raug[:n, :n])
        gt = np.ascontiguousarray(Raug[:n, n])
        diag = np.abs(np.diag(R))
        if diag.min() <= 1e-13 * diag.max():
            return None, None, None, False
        return R, gt, -scipy.linalg.solve_triangular(R, gt, check_finite=False), False

    def _refine(self, R, gt, du_osqp, y, iterations, previous: dict):
        """The compiled primal active-set method from OSQP's point made feasible, seeded
        with OSQP's active set and ``previous`` (the previous step's working set); its
        result is verified by :meth:`_verified_eqp`."""
        A, lo, hi = self.A, self._lo, self._hi
        guess = _active_set(A @ du_osqp, y, lo, hi)
        N = self.n // self.nu
        x0, feasible = active_set.feasible_point(np.ascontiguousarray(du_osqp), lo, hi, N,
                                                 self.nu, self.h)
        if not feasible:
            return QpSolution(None, QpStatus.INFEASIBLE, iterations)
        for i, side in previous.items():
            guess.setdefault(i, side)
        g = np.ascontiguousarray(R.T @ gt)
        Ax0 = A @ x0
        seed = sorted(i for i, side in guess.items()
                      if abs(Ax0[i] - (hi[i] if side > 0 else lo[i]))
                      <= PRIMAL_TOL * max(1.0, abs(hi[i] if side > 0 else lo[i])))
        x, rows, sides, _, its, status = active_set.primal_active_set(
            R, g, lo, hi, N, self.nu, self.h, x0, np.array(seed, np.int64),
            np.array([guess[i] for i in seed], np.int64), MAX_ACTIVE_SET_ITERATIONS,
            PRIMAL_TOL, DUAL_TOL)
        working = dict(zip(rows.tolist(), sides.tolist()))
        if status != active_set.STATUS_ITERATION_LIMIT:
            du, _, verdict = self._verified_eqp(working)
            if verdict == _VERIFIED:
                return QpSolution(du, QpStatus.OK_CONSTRAINED, iterations, its, _pairs(working))
        # The compiled iteration works in z = R du, whose accuracy follows cond(H); on a
        # QP near the limit of double precision (measured at a wall impact: cond(M) up to
        # 4e11) its working set can be wrong.  Continue with the same method on the
        # orthogonal-factorization subproblem of _verified_eqp (slower, rarely needed).
        candidates = [x0]
        if self._feasible(x):
            candidates.append(x)
        else:
            x, working = x0, {i: guess[i] for i in seed}
        du, working, more, ok = self._stable_active_set(x, working)
        self.stats["stable_refinement"] += 1
        if ok:
            return QpSolution(du, QpStatus.OK_CONSTRAINED, iterations, its + more,
                              _pairs(working))
        # not verified: apply the best feasible point met (the primal active-set iterates
        # stay feasible; OSQP's point made feasible is the last resort)
        if du is not None and np.all(np.isfinite(du)) and self._feasible(du):
            candidates.append(du)
        best = min(candidates, key=lambda v: float(np.sum(np.square(self._M @ v + self._c))))
        return QpSolution(best, QpStatus.INACCURATE, iterations, its + more)

    def _stable_active_set(self, x, working: dict, max_iter: int = 300):
        """The primal active-set method of :mod:`apc_drake.nmpc.active_set` with every
        subproblem solved by :meth:`_verified_eqp` (numpy).  ``x`` feasible, ``working``
        tight at ``x``.  Returns (du, working, iterations, verified).

        Near the limit of the arithmetic (a wall impact, cond(M) 3e11) even an
        extended-precision multiplier of about 1e-4 of the largest can have the wrong
        sign.  The step after a drop measures the same sign independently: in exact
        arithmetic it leaves the dropped bound into the feasible side (Nocedal & Wright,
        Thm. 16.5).  A step that would cross the bound instead says that the computed
        sign is rounding (measured at a wall impact, cond(M) = 3.3e11, before the
        constraint residual was refined in extended precision: a multiplier of at
        least 0 in 40-digit arithmetic came out as -0.24 of a largest 236, and the step
        after dropping it crossed its bound by 0.31 N).  The row then goes back into the
        working set, is not dropped again, and the next most negative multiplier is
        dropped instead, so the iterate stays feasible and the method does not cycle.
        The final check still holds every multiplier to :data:`DUAL_TOL`: a point
        whose only wrong signs are on such rows is reported unverified."""
        A, lo, hi = self.A, self._lo, self._hi
        working = dict(working)
        leaving = None
        weak: set = set()
        seen = set()
        for it in range(1, max_iter + 1):
            key = frozenset(working.items())
            if key in seen and leaving is None:
                # the same working set again without a drop in between: rounding has
                # made the method cycle (seen only on QPs near the limit of double
                # precision); stop rather than spin
                return x, working, it, False
            seen.add(key)
            if working:
                du, worst, verdict = self._verified_eqp(working, check_feasible=False,
                                                        weak=weak)
                if verdict == _DEPENDENT:
                    return x, working, it, False
            else:
                du = self._unconstrained
                worst, verdict = None, _VERIFIED
            p = du - x
            if leaving is not None:
                j, side_j = leaving
                outward = side_j * float(A[j] @ p)
                if outward > PRIMAL_TOL * max(1.0, float(np.max(np.abs(p)))):
                    # the step would cross the bound just dropped: its multiplier was
                    # zero within the rounding (see above)
                    working[j] = side_j
                    weak.add(j)
                    self.stats["not_dropped"] += 1
                    leaving = None
                    seen.discard(frozenset(working.items()))
                    continue
            if np.max(np.abs(p)) <= 1e-11 * max(1.0, float(np.max(np.abs(x)))):
                if verdict == _WRONG_SIGN:
                    leaving = (worst, working.pop(worst))
                    x = du
                    continue
                return self._final(du, working, weak, it)
            Ax, Ap = A @ x, A @ p
            free_up = np.ones(A.shape[0], bool)
            free_up[list(working)] = False
            free_dn = free_up.copy()
            if leaving is not None:
                # the bound just dropped cannot block the first step away from it (the
                # check above has made sure that the step does leave it); the row's
                # other bound can (a rate box crossed from one side to the other)
                (free_up if leaving[1] > 0 else free_dn)[leaving[0]] = False
                leaving = None
            # a row the step leaves unchanged up to rounding cannot block it: a row
            # dependent on the working rows has a.p = 0 in exact arithmetic, and adding
            # it would make the working set dependent (seen at a wall impact: a.p of
            # 1e-13 on a step of 100)
            small = 1e-12 * max(1.0, float(np.max(np.abs(p))))
            with np.errstate(divide="ignore", invalid="ignore"):
                up = free_up & (Ap > small) & np.isfinite(hi)
                dn = free_dn & (Ap < -small) & np.isfinite(lo)
                ratio = np.full(A.shape[0], np.inf)
                ratio[up] = (hi[up] - Ax[up]) / Ap[up]
                ratio[dn] = (lo[dn] - Ax[dn]) / Ap[dn]
            i = int(np.argmin(ratio))
            alpha = min(1.0, max(0.0, float(ratio[i])))
            if ratio[i] < 1.0:
                x = x + alpha * p
                working[i] = 1 if Ap[i] > 0 else -1
                continue
            # a full step: x is the subproblem's solution, so decide at once (going round
            # the loop would meet this working set again and read it as a cycle)
            x = du
            if verdict == _WRONG_SIGN:
                leaving = (worst, working.pop(worst))
                continue
            return self._final(du, working, weak, it)
        return x, working, max_iter, False

    def _final(self, du, working: dict, weak: set, it: int):
        """The stable method's last check: (du, working, iterations, verified)."""
        if not working:
            return du, working, it, True
        _, _, final = self._verified_eqp(working)
        return du, working, it, final == _VERIFIED

    def _kkt_signs(self, du, working: dict, lam) -> bool:
        """Every bound holds at ``du`` and every multiplier of the working rows pushes
        the right way (stationarity holds by construction of the subproblem)."""
        if not (np.all(np.isfinite(du)) and self._feasible(du)):
            return False
        signed = lam * np.array([working[i] for i in sorted(working)], float)
        return bool(signed.min() >= -DUAL_TOL * max(1.0, float(np.max(np.abs(lam)))))

    def _feasible(self, x) -> bool:
        Ax = self.A @ x
        tol = PRIMAL_TOL * np.maximum(1.0, np.maximum(np.abs(self._lo), np.abs(self._hi)))
        return bool(np.all(Ax >= self._lo - tol) and np.all(Ax <= self._hi + tol))

    def _verified_eqp(self, working: dict, check_feasible: bool = True, extended: bool = True,
                      weak: set = frozenset()):
        """Solve the QP with the ``working`` rows held at their bounds by a null-space
        least-squares method on ``M`` (orthogonal factorizations only, so its accuracy
        follows cond(M), not cond(H)), then check the KKT conditions: every bound holds,
        every multiplier pushes the right way and stationarity holds.  A check that fails
        on an ill-conditioned subproblem is decided again in extended precision
        (:func:`_refine_extended`) unless ``extended`` is False.  The multipliers of
        rows in ``weak`` are not checked (see :meth:`_stable_active_set`).

        Returns (du, row of the worst wrong-sign multiplier, verdict)."""
        M, c, A, lo, hi = self._M, self._c, self.A, self._lo, self._hi
        rows = sorted(i for i in working if np.isfinite(hi[i] if working[i] > 0 else lo[i]))
        n = self.n
        if not rows:
            return None, None, _DEPENDENT
        side = np.array([working[i] for i in rows], float)
        b = np.where(side > 0, hi[rows], lo[rows])
        Aa = A[rows]
        m = len(rows)
        if m > n:
            return None, None, _DEPENDENT
        Q, Rr = scipy.linalg.qr(Aa.T, check_finite=False)          # Aa' = Q1 R1
        R1 = Rr[:m, :m]
        d = np.abs(np.diag(R1))
        if d.min() <= 1e-10 * d.max():
            return None, None, _DEPENDENT
        Q1, Q2 = Q[:, :m], Q[:, m:]
        x_p = Q1 @ scipy.linalg.solve_triangular(R1, b, trans="T", check_finite=False)
        B = Qz = Rz = None
        if m < n:
            B = M @ Q2
            Qz, Rz = scipy.linalg.qr(B, mode="economic", check_finite=False)
            dz = np.abs(np.diag(Rz))
            if dz.min() <= 1e-14 * dz.max():
                return None, None, _DEPENDENT
            y = scipy.linalg.solve_triangular(Rz, -(Qz.T @ (M @ x_p + c)), check_finite=False)
            du = x_p + Q2 @ y
        else:
            du = x_p
        grad = M.T @ (M @ du + c)                                   # H du + g
        lam = -scipy.linalg.solve_triangular(R1, Q1.T @ grad, check_finite=False)
        if not (np.all(np.isfinite(du)) and np.all(np.isfinite(lam))):
            return None, None, _DEPENDENT
        skip = [i in weak for i in rows]
        k, verdict = self._kkt_verdict(du, lam, side, grad, Aa, check_feasible, skip)
        if (verdict != _VERIFIED and extended and EXTENDED and m < n
                and dz.max() > EXTENDED_PRECISION_COND * dz.min()):
            # At this conditioning double precision cannot decide the KKT conditions:
            # the gradient H du + g cancels terms of size ||M||^2 ||du|| (measured at a
            # wall impact: cond(M) 1e10, multipliers of 1e-3 next to 1e2, and rounding of
            # 1e-2 in each).  Refine the same subproblem with residuals in extended
            # precision and decide again.
            refined = _refine_extended(M, c, Aa, b, Q1, Q2, R1, B, Qz, Rz, du)
            if refined is not None:
                self.stats["extended_precision"] += 1
                du, lam, grad = refined
                k, verdict = self._kkt_verdict(du, lam, side, grad, Aa, check_feasible, skip)
        return du, (rows[k] if verdict == _WRONG_SIGN else None), verdict

    def _kkt_verdict(self, du, lam, side, grad, Aa, check_feasible: bool, skip):
        """(index of the worst multiplier, verdict) of the KKT check of
        :meth:`_verified_eqp`: bounds, multiplier signs, stationarity, in that order.
        ``grad`` may be in extended precision (the residual is then computed in it);
        ``skip`` flags rows whose sign is not held against the point (rows the stable
        active-set method will not drop again)."""
        if check_feasible and not self._feasible(du):
            return 0, _INFEASIBLE_POINT
        largest = max(1.0, float(np.max(np.abs(lam))))
        tol = np.full(lam.shape, DUAL_TOL * largest)
        tol[np.asarray(skip, bool)] = np.inf
        shortfall = lam * side + tol              # negative: a wrong sign beyond tolerance
        k = int(np.argmin(shortfall))
        if shortfall[k] < 0.0:
            return k, _WRONG_SIGN
        dtype = grad.dtype                        # double, or extended after refinement
        residual = float(np.linalg.norm(grad + Aa.T.astype(dtype, copy=False)
                                        @ lam.astype(dtype, copy=False)))
        M, c = self._M, self._c
        scale = np.linalg.norm(M.T @ c) + np.linalg.norm(M.T @ (M @ du))
        if residual > 1e-8 * max(scale, 1e-300):
            return k, _NOT_STATIONARY
        return k, _VERIFIED


_VERIFIED, _WRONG_SIGN, _INFEASIBLE_POINT, _NOT_STATIONARY, _DEPENDENT = range(5)


def _eqp_zspace(R, gt, A, lo, hi, working: dict):
    """The QP with the ``working`` rows at their bounds, solved in ``z = R du`` with the
    Cholesky factor (cheap; accurate when ``R`` is well conditioned).  Returns (du,
    multipliers in the order of ``sorted(working)``) or (None, None)."""
    rows = sorted(working)
    b = np.array([hi[i] if working[i] > 0 else lo[i] for i in rows])
    if not np.all(np.isfinite(b)):
        return None, None
    W = scipy.linalg.solve_triangular(R, A[rows].T, trans="T", check_finite=False).T
    S = W @ W.T
    try:
        lam = scipy.linalg.cho_solve(scipy.linalg.cho_factor(S, check_finite=False),
                                     -b - W @ gt, check_finite=False)
    except np.linalg.LinAlgError:
        return None, None
    du = -scipy.linalg.solve_triangular(R, gt + W.T @ lam, check_finite=False)
    return du, lam


def _refine_extended(M, c, Aa, b, Q1, Q2, R1, B, Qz, Rz, du0):
    """The working-set subproblem of :meth:`CondensedQpSolver._verified_eqp`,
    ``min ||M du + c||`` subject to ``Aa du = b``, by iterative refinement with the
    residuals of all its equations in extended precision: with ``r = -(M du + c)``,

        r + M du = -c,    Q2' M' r = 0,    Aa du = b,

    the corrections from the double-precision factorizations (``Aa' = Q1 R1``, null-space
    basis ``Q2``, ``B = M Q2 = Qz Rz``: Bjorck's refinement of the augmented
    least-squares system, plus the constraint residual along ``Q1``), starting from the
    double solution ``du0``, with ``du`` and ``r`` kept in extended precision.  The
    constraint residual matters: the multipliers of constraints along the stiffest
    directions of ``H`` react to it about ``||H||`` times over.  Each step multiplies
    the error by about ``cond(B)`` times double's unit roundoff (measured at a wall
    impact, cond(M) = 1e10: corrections of 3e-2, 5e-11, 3e-12 relative, then the floor).
    It stops when a correction no longer shrinks by 4x and succeeds when the last is
    below :data:`EXTENDED_SETTLED` relative.  Returns (du (double), multipliers
    (double), gradient ``H du + g`` (extended)) or None."""
    ld = np.longdouble
    Ml, Al, bl, cl = M.astype(ld), Aa.astype(ld), b.astype(ld), c.astype(ld)
    du = du0.astype(ld)
    r = -(Ml @ du + cl)
    previous = np.inf
    step = np.inf
    for _ in range(EXTENDED_REFINEMENT_STEPS):
        e1 = (-(Ml @ du + cl) - r).astype(float)
        e2 = (-(Q2.T.astype(ld) @ (Ml.T @ r))).astype(float)
        e3 = (bl - Al @ du).astype(float)
        d_p = Q1 @ scipy.linalg.solve_triangular(R1, e3, trans="T", check_finite=False)
        h1 = e1 - M @ d_p
        t = scipy.linalg.solve_triangular(Rz, e2, trans="T", check_finite=False)
        dy = scipy.linalg.solve_triangular(Rz, Qz.T @ h1 - t, check_finite=False)
        ddu = d_p + Q2 @ dy
        dr = h1 - B @ dy
        if not (np.all(np.isfinite(ddu)) and np.all(np.isfinite(dr))):
            return None
        du += ddu
        r += dr
        step = float(np.max(np.abs(ddu))) / max(1.0, float(np.max(np.abs(du))))
        if step > 0.25 * previous:
            break
        previous = step
    if step > EXTENDED_SETTLED:
        return None
    grad = -(Ml.T @ r)                                          # H du + g, extended
    lam = -scipy.linalg.solve_triangular(R1, (Q1.T.astype(ld) @ grad).astype(float),
                                         check_finite=False)
    return du.astype(float), lam, grad


def condition_number(R) -> float:
    """LAPACK's estimate of the 1-norm condition number of the upper-triangular ``R``
    (``dtrcon``, O(n^2); about 20 us at n = 90): the ``cond`` of :class:`QpSolution`.
    ``R'`` is passed as the lower-triangular Fortran-ordered view of the C-ordered ``R``
    (no copy), so the infinity norm of ``R'`` is the 1-norm of ``R``."""
    rcond, info = scipy.linalg.lapack.dtrcon(R.T, norm="I", uplo="L")
    if info != 0 or not np.isfinite(rcond):
        return float("nan")
    return float("inf") if rcond <= 0.0 else float(1.0 / rcond)


def _pairs(working: dict) -> tuple:
    return tuple(sorted((int(i), int(side)) for i, side in working.items()))


def _inaccurate(result) -> bool:
    """OSQP's "solved inaccurate" (status 2), which Drake reports as success."""
    return int(getattr(result.get_solver_details(), "status_val", 1)) == 2


def _iterations(result) -> int:
    details = result.get_solver_details()
    return int(getattr(details, "iter", getattr(details, "iterations", -1)))


def _active_set(Ax, y, lo, hi) -> dict:
    """OSQP's active set: {row: +1 upper, -1 lower} from its multipliers (y > 0 at an
    upper bound, y < 0 at a lower bound) and the constraint values."""
    scale = max(1.0, float(np.max(np.abs(y)))) if y.size else 1.0
    active = {}
    for i in np.flatnonzero(np.abs(y) > 1e-7 * scale):
        active[int(i)] = 1 if y[i] > 0 else -1
    for i in np.flatnonzero(Ax <= lo + 1e-7 * np.maximum(1.0, np.abs(lo))):
        active.setdefault(int(i), -1)
    for i in np.flatnonzero(Ax >= hi - 1e-7 * np.maximum(1.0, np.abs(hi))):
        active.setdefault(int(i), 1)
    return active

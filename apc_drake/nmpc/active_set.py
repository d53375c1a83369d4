"""The QP of one RTI step in its multiple-shooting form, solved exactly: a primal
active-set method whose subproblems are solved by a Riccati recursion (compiled).

The QP (see :mod:`apc_drake.nmpc.qp`) has the state deviations ``dx_k`` and the input
deviations ``du_k`` as variables and the linearized dynamics as equality constraints:

    minimize    sum_k 1/2 dx_k' Q_k dx_k + q_k' dx_k + 1/2 rho || U_k + du_k ||^2
    subject to  dx_0 = e0,   dx_{k+1} = A_k dx_k + B_k du_k + g_k
                lo_t <= h sum_{j<=k} du_j <= hi_t      (thrust at node k+1, eq. 6f)
                lo_u <= du <= hi_u                      (thrust rates, eq. 6g)

The thrusts are states, integrated exactly from the inputs (eq. 3, ``gamma+ = gamma +
h u`` per rotor), so the thrust bounds are cumulative sums of the inputs: the bounds are
written, as rows of ``[A_t; I]`` on the stacked inputs ``du`` (rows ``0 .. n-1`` the
thrust of rotor ``i`` at node ``k+1``, index ``k nu + i``; rows ``n .. 2n-1`` the rates),
exactly as for the condensed QP, but the cost is never condensed.

**Why not condensed.**  At a wall the force held over the horizon makes the predicted
pitch an inverted pendulum; the condensed least-squares matrix then holds sensitivities
grown about 1e7-fold and its condition number reaches 1e10-1e12 (the Hessian's is its
square), so double precision cannot decide the signs of the multipliers.  The Riccati
recursion never forms those sensitivities: it propagates the cost-to-go ``P_k``
backward, which the optimal feedback keeps bounded, and factorizes only the stage
Hessians ``R_k = rho I + B_k' P_{k+1} B_k`` (6 x 6).  The gradient with respect to the
inputs comes from the adjoint recursion of the dynamics, so the multipliers are computed
without the cancellation of ``H du + g`` that the condensed form suffers.

**Working sets as stage feedback.**  With a working set of bounds held as equalities,
every input component of a stage is either free, fixed by its rate bound
(``du_{k,i} = b``), or fixed by the thrust bound of the next node, which is the state
feedback ``du_{k,i} = (b + c_{k,i} - dx_k[gamma_i]) / h`` (``c`` the free response of the
thrusts).  A rate and a thrust bound of the same stage and rotor are the rate bound and
the thrust bound of the node before (the thrust row minus ``h`` times the rate row), so
such pairs are moved one stage back; a working set that is still not one equation per
input component is linearly dependent and rejected.  The recursion then solves the
equality-constrained QP exactly; its multipliers follow by back substitution along each
rotor.  The active-set method itself is Nocedal & Wright's Alg. 16.3 (primal, feasible
iterates), except that every bound whose multiplier has the wrong sign is dropped at
once (measured on the QPs of a wall impact: 962 iterations instead of 1544, the longest
120 instead of 264, where the previous step's working set was mostly wrong).  The step
after a drop must leave the dropped bounds into the feasible side; the bounds it would
cross are put back, and when a single dropped bound is crossed its multiplier was zero
within the rounding (Thm. 16.5), so it is kept and never dropped again.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from apc_drake.nmpc import interior
from apc_drake.nmpc.qp_kernels import (_chol_solve, _cholesky, _solve_rows,  # noqa: F401
                                        a_times, monotonic)

STATUS_CONVERGED = 0
STATUS_ITERATION_LIMIT = 1
STATUS_DEPENDENT = 2
"""A working set that is linearly dependent (never produced by the method itself from an
independent start; reported if a hot start is)."""
STATUS_NOT_CONVEX = 3
"""A stage Hessian that is not numerically positive definite."""
STATUS_INFEASIBLE = 4
STATUS_CYCLING = 5
"""The method met no progress within its iteration cap after taking a drop back."""
STATUS_DEADLINE = 6
"""The wall clock passed the solve's deadline: the point satisfies every bound (the
iterates stay feasible) but its KKT conditions are not verified."""

FREE, RATE, THRUST = 0, 1, 2


# ---------------------------------------------------------------------------- helpers
# (element loops instead of slice assignment: numba compiles the error formatting of a
# slice assignment's shape check for each shape, seconds per process on a cold cache)
@njit(cache=True, error_model="numpy")
def _copy1(dst, src):
    """dst[:] = src for 1-D arrays."""
    for i in range(src.shape[0]):
        dst[i] = src[i]


@njit(cache=True, error_model="numpy")
def _copy2(dst, src):
    """dst[:, :] = src for 2-D arrays."""
    for i in range(src.shape[0]):
        for j in range(src.shape[1]):
            dst[i, j] = src[i, j]


@njit(cache=True, error_model="numpy")
def feasible_point(x, lo, hi, N, nu, h):
    """The point nearest ``x`` node by node that satisfies every bound: per rotor, the
    thrusts from which the later bounds can still be met are intervals, found by a
    backward sweep; the forward sweep clips each rate to its bounds and to what keeps
    the next thrust in its interval.  Returns (point, ok); not ok: no point satisfies
    the bounds."""
    n = N * nu
    out = x.copy()
    ilo = np.empty(N + 1)
    ihi = np.empty(N + 1)
    for i in range(nu):
        # ilo[k], ihi[k]: the thrust h sum_{j<k} du_j from which nodes k.. stay feasible
        ilo[N] = lo[(N - 1) * nu + i]
        ihi[N] = hi[(N - 1) * nu + i]
        for k in range(N - 1, -1, -1):
            j = k * nu + i
            a = ilo[k + 1] - h * hi[n + j]
            b = ihi[k + 1] - h * lo[n + j]
            if k > 0:
                a = max(a, lo[j - nu])
                b = min(b, hi[j - nu])
            if not a <= b:
                return out, False
            ilo[k], ihi[k] = a, b
        if not (ilo[0] <= 0.0 <= ihi[0]):
            return out, False
        acc = 0.0
        for k in range(N):
            j = k * nu + i
            lower = max(lo[n + j], (ilo[k + 1] - acc) / h)
            upper = min(hi[n + j], (ihi[k + 1] - acc) / h)
            if lower > upper:           # only by rounding: the intervals say otherwise
                upper = lower
            v = out[j]
            if not np.isfinite(v):
                v = 0.0
            out[j] = min(max(v, lower), upper)
            acc += h * out[j]
    return out, True


@njit(cache=True, error_model="numpy")
def stage_costs(Cw, rw, Q, q):
    """Q_k = Cw_k' Cw_k and q_k = Cw_k' rw_k for the weighted residual rows ``Cw``
    (N+1, m, nx) and residuals ``rw`` (N+1, m); the zeros of Cw are skipped."""
    n1, m, nx = Cw.shape
    idx = np.empty(nx, np.int64)
    for k in range(n1):
        for a in range(nx):
            q[k, a] = 0.0
            for b in range(nx):
                Q[k, a, b] = 0.0
        for r in range(m):
            cnt = 0
            for a in range(nx):
                if Cw[k, r, a] != 0.0:
                    idx[cnt] = a
                    cnt += 1
            w = rw[k, r]
            for s in range(cnt):
                a = idx[s]
                ca = Cw[k, r, a]
                q[k, a] += ca * w
                for t in range(cnt):
                    b = idx[t]
                    Q[k, a, b] += ca * Cw[k, r, b]


@njit(cache=True, error_model="numpy")
def free_thrust(A, gap, e0, g0, nu, cg):
    """The free response (du = 0) of the thrusts, cg (N+1, nu): columns g0 .. g0+nu-1
    of the state deviations."""
    N, nx = A.shape[0], A.shape[1]
    c = e0.copy()
    cn = np.empty(nx)
    for i in range(nu):
        cg[0, i] = c[g0 + i]
    for k in range(N):
        for a in range(nx):
            acc = gap[k, a]
            for b in range(nx):
                v = A[k, a, b]
                if v != 0.0:
                    acc += v * c[b]
            cn[a] = acc
        _copy1(c, cn)
        for i in range(nu):
            cg[k + 1, i] = c[g0 + i]


@njit(cache=True, error_model="numpy")
def eliminate_exogenous(A, B, gap, e0, Q, q, ci, si, Ar, Br, gapr, e0r, Qr, qr, xs):
    """The QP on the states ``ci`` alone, the states ``si`` eliminated: states the inputs
    never reach (``B[:, si] = 0`` and ``A[:, si, ci] = 0``, structurally), whose
    deviations ``xs`` (N+1, len(si)) follow from ``e0`` and the gaps alone.  Their
    effect enters the rest as gaps, ``gapr_k = gap_k[ci] + A_k[ci, si] xs_k``, and as
    linear costs, ``qr_k = q_k[ci] + Q_k[ci, si] xs_k`` (the constant term dropped), so
    the reduced QP has the same input minimizer, exactly.  Writes ``Ar`` (N, nc, nc),
    ``Br``, ``gapr``, ``e0r``, ``Qr`` (N+1, nc, nc), ``qr`` and ``xs``."""
    N, nu = B.shape[0], B.shape[2]
    nc, ns = ci.size, si.size
    for s in range(ns):
        xs[0, s] = e0[si[s]]
    for k in range(N):
        for s in range(ns):
            r = si[s]
            acc = gap[k, r]
            for t in range(ns):
                acc += A[k, r, si[t]] * xs[k, t]
            xs[k + 1, s] = acc
    for k in range(N):
        for a in range(nc):
            r = ci[a]
            acc = gap[k, r]
            for t in range(ns):
                acc += A[k, r, si[t]] * xs[k, t]
            gapr[k, a] = acc
            for b in range(nc):
                Ar[k, a, b] = A[k, r, ci[b]]
            for j in range(nu):
                Br[k, a, j] = B[k, r, j]
    for k in range(N + 1):
        for a in range(nc):
            r = ci[a]
            acc = q[k, r]
            for t in range(ns):
                acc += Q[k, r, si[t]] * xs[k, t]
            qr[k, a] = acc
            for b in range(nc):
                Qr[k, a, b] = Q[k, r, ci[b]]
    for a in range(nc):
        e0r[a] = e0[ci[a]]


@njit(cache=True, error_model="numpy", fastmath={"reassoc"})
def _nan_sum(x):
    """The sum of ``x - x`` over the entries: 0 when every entry is finite, NaN when one
    is not (``inf - inf`` is NaN).  Only reassociation is allowed, so that the sum is
    vectorized; NaN and inf keep their IEEE meaning."""
    acc = 0.0
    for i in range(x.size):
        acc += x[i] - x[i]
    return acc


@njit(cache=True, error_model="numpy")
def _all_finite1(x):
    return _nan_sum(x) == 0.0


@njit(cache=True, error_model="numpy")
def all_finite(A, B, gap, e0, Cw, rw, U):
    """Whether every entry of the QP's data is finite."""
    acc = (_nan_sum(A.ravel()) + _nan_sum(B.ravel()) + _nan_sum(Cw.ravel())
           + _nan_sum(gap.ravel()) + _nan_sum(rw.ravel()) + _nan_sum(U.ravel())
           + _nan_sum(e0))
    return acc == 0.0


# ---------------------------------------------------------------------- working sets
@njit(cache=True, error_model="numpy")
def stage_equations(wside, lo, hi, N, nu, h, kind, val, origin, final):
    """The working set ``wside`` (2n: 0 out, +1 upper, -1 lower bound held) as one
    equation per input component: ``kind`` (N, nu) FREE / RATE / THRUST, ``val`` its
    right-hand side (the rate, or the value of ``h sum_{j<=k} du_j``).  A thrust row met
    together with a rate row of its stage moves one stage back (see the module
    docstring); ``origin[k, i]`` is then the stage of the thrust row that passed the
    rate row (k, i) (-1: none) and ``final[k, i]`` the stage where the thrust row of
    stage k ended (-1: not in the working set).  Returns False for a dependent set."""
    n = N * nu
    for i in range(nu):
        pend = False
        pend_b = 0.0
        pend_o = -1
        for k in range(N - 1, -1, -1):
            r_t = k * nu + i
            r_u = n + r_t
            origin[k, i] = -1
            final[k, i] = -1
            has_t = wside[r_t] != 0
            has_r = wside[r_u] != 0
            if has_t and pend:
                return False
            T = False
            tb = 0.0
            to = -1
            if has_t:
                T = True
                tb = hi[r_t] if wside[r_t] > 0 else lo[r_t]
                to = k
            elif pend:
                T = True
                tb = pend_b
                to = pend_o
            pend = False
            if has_r:
                rb = hi[r_u] if wside[r_u] > 0 else lo[r_u]
                kind[k, i] = RATE
                val[k, i] = rb
                if T:
                    if k == 0:
                        return False
                    origin[k, i] = to
                    pend = True
                    pend_b = tb - h * rb
                    pend_o = to
            elif T:
                kind[k, i] = THRUST
                val[k, i] = tb
                final[to, i] = k
            else:
                kind[k, i] = FREE
                val[k, i] = 0.0
    return True


# ---------------------------------------------------------------------------- Riccati
@njit(cache=True, error_model="numpy")
def _cond1(S, L, n, tmp):
    """The 1-norm condition number of the leading n x n block of the SPD ``S`` from its
    Cholesky factor ``L`` (the inverse formed column by column; within a factor n of
    the 2-norm one)."""
    norm = 0.0
    for j in range(n):
        col = 0.0
        for i in range(n):
            col += abs(S[i, j])
        norm = max(norm, col)
    inv = 0.0
    for j in range(n):
        for i in range(n):
            tmp[i] = 1.0 if i == j else 0.0
        _chol_solve(L, n, tmp)
        col = 0.0
        for i in range(n):
            col += abs(tmp[i])
        inv = max(inv, col)
    return norm * inv


@njit(cache=True, error_model="numpy")
def eqp(A, B, gap, e0, Q, q, U, rho, h, g0, cg, kind, val, K, kff, dx, du, gu, Pall, pall,
        condk, kstart):
    """The equality-constrained QP of the stage equations (``kind``, ``val``) by a
    Riccati recursion: writes the input deviations ``du`` (N, nu), the state
    deviations ``dx`` (N+1, nx) and the gradient of the cost with respect to the inputs
    ``gu`` (N, nu, through the adjoint of the dynamics); ``K``, ``kff`` (the stage
    feedback); ``Pall``, ``pall`` (N+1, ...) the cost-to-go and
    ``condk`` (N) the 1-norm condition number of each stage Hessian.  Only the stages
    ``kstart`` down to 0 are recomputed: the later ones (their equations unchanged)
    keep their cost-to-go, feedback and condition number from the previous call.
    Returns (ok, the largest condition number of a stage Hessian); not ok: a stage
    Hessian is not numerically positive definite."""
    N, nx, nu = B.shape[0], B.shape[1], B.shape[2]
    if kstart >= N - 1:
        kstart = N - 1
        _copy2(Pall[N], Q[N])
        _copy1(pall[N], q[N])
    P = Pall[kstart + 1].copy()
    p = pall[kstart + 1].copy()
    At = np.empty((nx, nx))
    gt = np.empty(nx)
    L = np.empty((nu, nu))
    free = np.empty(nu, np.int64)
    tmp = np.empty(nu)
    # the stage's buffers, allocated once (the leading rows of a C-contiguous buffer are
    # a C-contiguous array, so the BLAS products below write into them in place)
    mmax = nx + nu + 1
    MT = np.empty((mmax, nx))
    YT = np.empty((mmax, nx))
    Zflat = np.empty(mmax * mmax)
    Pn = np.empty((nx, nx))
    pn = np.empty(nx)
    Ruu = np.empty((nu, nu))
    Rx = np.empty((nu, nx + 1))     # [Rux, ru]: the free inputs' coupling and gradient
    KX = np.empty((nu, nx + 1))     # Ruu^-1 [Rux, ru] = -[K, kff] of the free inputs
    for k in range(kstart, -1, -1):
        Bk = B[k]
        # the stage with its fixed components substituted
        _copy2(At, A[k])
        _copy1(gt, gap[k])
        nf = 0
        for i in range(nu):
            for a in range(nx):
                K[k, i, a] = 0.0
            if kind[k, i] == FREE:
                free[nf] = i
                nf += 1
                kff[k, i] = 0.0
            elif kind[k, i] == RATE:
                d = val[k, i]
                for a in range(nx):
                    gt[a] += Bk[a, i] * d
                kff[k, i] = d
            else:
                d = (val[k, i] + cg[k, i]) / h
                for a in range(nx):
                    gt[a] += Bk[a, i] * d
                    At[a, g0 + i] -= Bk[a, i] / h
                K[k, i, g0 + i] = -1.0 / h
                kff[k, i] = d
        # dense products (BLAS), two for the stage: with M = [At, B_free, gt] (its
        # transpose MT built), YT = M' P = (P M)' (P symmetric; its last row + p) and
        # Z = M' (P M) hold At' P At, At' (P gt + p), Rux = B_free' P At,
        # Ruu = B_free' P B_free and B_free' (P gt + p)
        m = nx + nf + 1
        for a in range(nx):
            for b in range(nx):
                MT[b, a] = At[a, b]
            for s in range(nf):
                MT[nx + s, a] = Bk[a, free[s]]
            MT[nx + nf, a] = gt[a]
        Mv = MT[:m]
        Yv = YT[:m]
        Z = Zflat[:m * m].reshape((m, m))
        np.dot(Mv, P, Yv)
        for a in range(nx):
            Yv[m - 1, a] += p[a]
        np.dot(Mv, Yv.T, Z)
        for a in range(nx):
            for b in range(nx):
                Pn[a, b] = Q[k, a, b] + Z[a, b]
            pn[a] = q[k, a] + Z[a, m - 1]
        for i in range(nu):
            if kind[k, i] == THRUST:
                gi = g0 + i
                Pn[gi, gi] += rho / (h * h)
                pn[gi] -= rho / h * (U[k, i] + kff[k, i])
        condk[k] = 1.0
        if nf > 0:
            for s in range(nf):
                for t in range(nf):
                    Ruu[s, t] = Z[nx + s, nx + t]
                Ruu[s, s] += rho
                for b in range(nx):
                    Rx[s, b] = Z[nx + s, b]
                Rx[s, nx] = Z[nx + s, m - 1] + rho * U[k, free[s]]
            if not _cholesky(Ruu, nf, L):
                return False, np.inf
            condk[k] = _cond1(Ruu, L, nf, tmp)
            # the feedback of the free components, K = -Ruu^-1 Rux and kff = -Ruu^-1 ru,
            # through [W, w] = L^-1 [Rux, ru] (in place in Rx); the cost-to-go gains
            # Rux' K = -W' W and Rux' kff = -W' w
            _solve_rows(L, nf, Rx, KX)
            for s in range(nf):
                kff[k, free[s]] = -KX[s, nx]
                for b in range(nx):
                    K[k, free[s], b] = -KX[s, b]
        # the upper triangle of P = Q + Z - W' W (Z's two triangles averaged; no W
        # without free inputs), mirrored, and pn -= W' w
        for a in range(nx):
            acc = 0.0
            for s in range(nf):
                acc += Rx[s, a] * Rx[s, nx]
            pn[a] -= acc
            for b in range(a, nx):
                acc = 0.5 * (Pn[a, b] + Pn[b, a])
                for s in range(nf):
                    acc -= Rx[s, a] * Rx[s, b]
                P[a, b] = acc
                P[b, a] = acc
        _copy1(p, pn)
        _copy2(Pall[k], P)
        _copy1(pall[k], p)
    # forward: the original dynamics with the stage feedback
    for a in range(nx):
        dx[0, a] = e0[a]
    for k in range(N):
        for i in range(nu):
            acc = kff[k, i]
            for a in range(nx):
                acc += K[k, i, a] * dx[k, a]
            if kind[k, i] == RATE:
                acc = val[k, i]
            du[k, i] = acc
        for a in range(nx):
            acc = gap[k, a]
            for b in range(nx):
                acc += A[k, a, b] * dx[k, b]
            for i in range(nu):
                acc += B[k, a, i] * du[k, i]
            dx[k + 1, a] = acc
    # adjoint: lam_N = Q_N dx_N + q_N, gu_k = rho (U_k + du_k) + B_k' lam_{k+1},
    # lam_k = Q_k dx_k + q_k + A_k' lam_{k+1}
    lam = np.empty(nx)
    lam_n = np.empty(nx)
    for a in range(nx):
        acc = q[N, a]
        for b in range(nx):
            acc += Q[N, a, b] * dx[N, b]
        lam[a] = acc
    for k in range(N - 1, -1, -1):
        for i in range(nu):
            acc = rho * (U[k, i] + du[k, i])
            for a in range(nx):
                acc += B[k, a, i] * lam[a]
            gu[k, i] = acc
        if k == 0:
            break
        for a in range(nx):
            acc = q[k, a]
            for b in range(nx):
                acc += Q[k, a, b] * dx[k, b]
            lam_n[a] = acc
        for b in range(nx):
            lb = lam[b]
            for a in range(nx):
                lam_n[a] += A[k, b, a] * lb
        _copy1(lam, lam_n)
    cond = 1.0
    for k in range(N):
        cond = max(cond, condk[k])
    return True, cond


@njit(cache=True, error_model="numpy")
def multipliers(gu, kind, origin, final, wside, N, nu, h, nu_out):
    """The multipliers of the working rows (``nu_out`` (2n), zero off the working set)
    from the stationarity conditions ``gu + [A_t; I]' nu = 0``, by back substitution
    along each rotor in the stage equations of :func:`stage_equations`, mapped back to
    the working rows.  Returns the largest stationarity residual of the free components
    and the scale it is relative to (the largest |gu|, or 1)."""
    n = N * nu
    conv = np.zeros((N, nu))
    worst = 0.0
    scale = 1.0
    for k in range(N):
        for i in range(nu):
            a = abs(gu[k, i])
            if a > scale:
                scale = a
    for i in range(nu):
        S = 0.0
        for k in range(N - 1, -1, -1):
            g = gu[k, i]
            if kind[k, i] == FREE:
                res = abs(g + h * S)
                if res > worst:
                    worst = res
            elif kind[k, i] == RATE:
                conv[k, i] = -(g + h * S)
            else:
                v = -g / h - S
                conv[k, i] = v
                S += v
    for j in range(2 * n):
        nu_out[j] = 0.0
    for k in range(N):
        for i in range(nu):
            r_t = k * nu + i
            if wside[r_t] != 0:
                nu_out[r_t] = conv[final[k, i], i]
    for k in range(N):
        for i in range(nu):
            r_u = n + k * nu + i
            if wside[r_u] != 0:
                v = conv[k, i]
                o = origin[k, i]
                if o >= 0:
                    v -= h * nu_out[o * nu + i]
                nu_out[r_u] = v
    return worst, scale


# ------------------------------------------------------------------------- the method
@njit(cache=True)
def _workspace(N, nx, nu):
    """(kind, val, origin, final, K, kff, dx, du, gu, Pall, pall, condk, prev_kind,
    prev_val): the arrays of :func:`stage_equations` and :func:`eqp`, and the stage
    equations of the last subproblem solved (to recompute only the stages that
    changed)."""
    return (np.zeros((N, nu), np.int64), np.zeros((N, nu)), np.zeros((N, nu), np.int64),
            np.zeros((N, nu), np.int64), np.zeros((N, nu, nx)), np.zeros((N, nu)),
            np.zeros((N + 1, nx)), np.zeros((N, nu)), np.zeros((N, nu)),
            np.zeros((N + 1, nx, nx)), np.zeros((N + 1, nx)), np.ones(N),
            np.full((N, nu), -1, np.int64), np.zeros((N, nu)))


@njit(cache=True, error_model="numpy")
def _subproblem(A, B, gap, e0, Q, q, U, rho, h, g0, cg, wk):
    """:func:`eqp` for the stage equations in the workspace ``wk``, recomputing the
    backward recursion only from the last stage whose equation changed since the
    previous call."""
    (kind, val, origin, final, K, kff, dx, du, gu, Pall, pall, condk, prev_kind,
     prev_val) = wk
    N, nu = kind.shape
    kstart = -1
    for k in range(N - 1, -1, -1):
        for i in range(nu):
            if kind[k, i] != prev_kind[k, i] or val[k, i] != prev_val[k, i]:
                kstart = k
                break
        if kstart >= 0:
            break
    ok, cond = eqp(A, B, gap, e0, Q, q, U, rho, h, g0, cg, kind, val, K, kff, dx, du, gu,
                   Pall, pall, condk, kstart)
    if ok:
        _copy2(prev_kind, kind)
        _copy2(prev_val, val)
    else:
        prev_kind[:, :] = -1
    return ok, cond


@njit(cache=True, error_model="numpy")
def solve(A, B, gap, e0, Q, q, U, rho, h, g0, cg, lo, hi, x0, wside, max_iter, tol_p,
          tol_d, tol_s, du_out, wk, deadline, longest0=0.0):
    """Primal active-set method (see the module docstring) from the feasible point
    ``x0`` (n) and the working set ``wside`` (2n, tight at x0, changed in place);
    ``wk`` from :func:`_workspace`.  Writes the solution to ``du_out`` (n).  Returns
    (status, iterations, largest condition number of a stage Hessian of the final
    subproblem, stationarity residual relative).  When one more iteration (as long as
    the longest so far, at least ``longest0`` s: the estimate before the first) would end
    past ``deadline`` (the clock of :func:`monotonic`; ``inf``: none), it stops with its
    current iterate, which satisfies every bound (:data:`STATUS_DEADLINE`)."""
    N, nu = B.shape[0], B.shape[2]
    n = N * nu
    kind, val, origin, final = wk[0], wk[1], wk[2], wk[3]
    du, gu = wk[7], wk[8]
    lam = np.zeros(2 * n)
    x = x0.copy()
    p = np.empty(n)
    Ax = np.empty(2 * n)
    Ap = np.empty(2 * n)
    weak = np.zeros(2 * n, np.bool_)
    dropped = np.zeros(2 * n, np.int64)     # the side of each bound just dropped
    ndropped = 0
    cond = np.nan
    timed = deadline < np.inf
    t_last = monotonic() if timed else 0.0
    longest = longest0                  # the longest iteration so far (s)
    for it in range(1, max_iter + 1):
        if timed:
            now = monotonic()
            longest = max(longest, now - t_last)
            t_last = now
            if now + longest > deadline:     # the next iteration would end too late
                _copy1(du_out, x)
                return STATUS_DEADLINE, it - 1, cond, np.nan
        if not stage_equations(wside, lo, hi, N, nu, h, kind, val, origin, final):
            _copy1(du_out, x)
            return STATUS_DEPENDENT, it, cond, np.nan
        ok, cond = _subproblem(A, B, gap, e0, Q, q, U, rho, h, g0, cg, wk)
        if not ok:
            _copy1(du_out, x)
            return STATUS_NOT_CONVEX, it, np.inf, np.nan
        pmax = 0.0
        xmax = 1.0
        for j in range(n):
            p[j] = du[j // nu, j % nu] - x[j]
            pmax = max(pmax, abs(p[j]))
            xmax = max(xmax, abs(x[j]))
        a_times(p, N, nu, h, Ap)
        if ndropped > 0:
            # a step that would cross a bound just dropped: with one bound dropped, its
            # multiplier was zero within the rounding, so the bound is kept and never
            # dropped again; with several, the crossed ones are put back and the
            # subproblem solved again
            crossed = 0
            for r in range(2 * n):
                if dropped[r] != 0 and dropped[r] * Ap[r] > tol_p * max(1.0, pmax):
                    wside[r] = dropped[r]
                    if ndropped == 1:
                        weak[r] = True
                    dropped[r] = 0
                    crossed += 1
            if crossed > 0:
                ndropped -= crossed
                continue
        full = True
        if pmax > 1e-11 * xmax:
            a_times(x, N, nu, h, Ax)
            small = 1e-12 * max(1.0, pmax)
            best = np.inf
            block = -1
            for r in range(2 * n):
                if wside[r] != 0:
                    continue
                side_r = dropped[r]
                if side_r != 0:
                    # a bound just dropped cannot block the step away from it; its
                    # other bound (a box crossed from side to side) can
                    if side_r > 0 and Ap[r] < -small and np.isfinite(lo[r]):
                        ratio = (lo[r] - Ax[r]) / Ap[r]
                    elif side_r < 0 and Ap[r] > small and np.isfinite(hi[r]):
                        ratio = (hi[r] - Ax[r]) / Ap[r]
                    else:
                        continue
                elif Ap[r] > small and np.isfinite(hi[r]):
                    ratio = (hi[r] - Ax[r]) / Ap[r]
                elif Ap[r] < -small and np.isfinite(lo[r]):
                    ratio = (lo[r] - Ax[r]) / Ap[r]
                else:
                    continue
                if ratio < best:
                    best = ratio
                    block = r
            if block >= 0 and best < 1.0:
                alpha = max(0.0, best)
                for j in range(n):
                    x[j] += alpha * p[j]
                wside[block] = 1 if Ap[block] > 0 else -1
                full = False
        if ndropped > 0:
            dropped[:] = 0
            ndropped = 0
        if not full:
            continue
        for j in range(n):
            x[j] = du[j // nu, j % nu]
        worst_res, scale = multipliers(gu, kind, origin, final, wside, N, nu, h, lam)
        largest = 1.0
        for r in range(2 * n):
            if wside[r] != 0 and abs(lam[r]) > largest:
                largest = abs(lam[r])
        # drop every bound whose multiplier has the wrong sign (beyond tolerance)
        for r in range(2 * n):
            if wside[r] != 0 and not weak[r] and lam[r] * wside[r] < -tol_d * largest:
                dropped[r] = wside[r]
                ndropped += 1
        if ndropped == 0:
            # every multiplier of the right sign (the weak rows included, to tolerance)
            verified = worst_res <= tol_s * scale
            for r in range(2 * n):
                if wside[r] != 0 and lam[r] * wside[r] < -tol_d * largest:
                    verified = False
            _copy1(du_out, x)
            return (STATUS_CONVERGED if verified else STATUS_CYCLING), it, cond, \
                worst_res / scale
        for r in range(2 * n):
            if dropped[r] != 0:
                wside[r] = 0
    _copy1(du_out, x)
    return STATUS_ITERATION_LIMIT, max_iter, cond, np.nan


PATH_UNCONSTRAINED, PATH_HOT_START, PATH_ACTIVE_SET, PATH_INTERIOR = 0, 1, 2, 3

IPM_TOL = 1e-12
"""Convergence tolerance of the interior-point stage (:func:`apc_drake.nmpc.interior.solve`):
only its working set is used, the active-set method makes it exact."""


@njit(cache=True, error_model="numpy")
def _feasible(v, lo, hi, N, nu, h, tol, Av):
    a_times(v, N, nu, h, Av)
    for r in range(Av.size):
        t = tol * max(1.0, max(abs(lo[r]) if np.isfinite(lo[r]) else 0.0,
                               abs(hi[r]) if np.isfinite(hi[r]) else 0.0))
        if not (Av[r] >= lo[r] - t and Av[r] <= hi[r] + t):
            return False
    return True


@njit(cache=True, error_model="numpy")
def solve_step(A, B, gap, e0, Q, q, U, rho, h, g0, cg, lo, hi, hot, max_iter, tol_p,
               tol_d, tol_s, du_out, wside, deadline, wk, ipm_iter, iwk):
    """The QP of one RTI step: (1) the unconstrained minimizer (empty working set); if it
    satisfies every bound it is the solution; (2) else the hot start ``hot`` (2n, the
    previous step's working set), accepted if its subproblem's solution is feasible and
    its multipliers have the right signs; (3) else, with ``ipm_iter`` > 0, the
    interior-point method (:mod:`apc_drake.nmpc.interior`, at most ``ipm_iter``
    iterations, workspace ``iwk``) from the hot start's (or the unconstrained) solution,
    whose working set replaces the hot start, and then the active-set method of
    :func:`solve` from that point made feasible (the nearest point with the hot start's
    bounds pinned, rotor by rotor, where the bounds allow it), with the hot-start bounds
    that are tight there (without a hot start, every bound tight there) as its working
    set.  ``cg`` is the free response of the thrusts (:func:`free_thrust`).  Writes
    ``du_out`` (n) and the final working set ``wside`` (2n); ``deadline`` stops stage
    (3) (see :func:`solve`); ``wk`` is a workspace of :func:`_workspace` for these
    sizes (its contents are not used: every stage is recomputed for the new data).
    Returns (status, path, iterations of the active-set method, condition number,
    stationarity residual relative)."""
    N, nu = B.shape[0], B.shape[2]
    n = N * nu
    prev_kind = wk[12]
    for k in range(N):
        for i in range(nu):
            prev_kind[k, i] = -1            # new data: the recursion starts at stage N-1
    kind, val, origin, final = wk[0], wk[1], wk[2], wk[3]
    du, gu = wk[7], wk[8]
    Av = np.empty(2 * n)
    lam = np.empty(2 * n)
    for r in range(2 * n):
        wside[r] = 0
    for k in range(N):
        for i in range(nu):
            kind[k, i] = FREE
    # with a deadline the unconstrained solve (one Riccati factorization and its passes)
    # is timed: it is both stage-(3) methods' estimate of one iteration before their first
    # (an interior-point iteration took 0.91-1.00 times as long on 23 recorded QPs;
    # without an estimate the first iteration was not foreseen, and QPs stopped at a
    # 1.8 ms deadline had ended 1.78 ms after the RTI step's start, median, up to 2.03;
    # docs/nmpc.md)
    timed = deadline < np.inf
    t_sub = monotonic() if timed else 0.0
    ok, cond = _subproblem(A, B, gap, e0, Q, q, U, rho, h, g0, cg, wk)
    t_sub = monotonic() - t_sub if timed else 0.0
    if not ok:
        return STATUS_NOT_CONVEX, PATH_UNCONSTRAINED, 0, np.inf, np.nan
    start = du.reshape(n).copy()
    if _feasible(start, lo, hi, N, nu, h, tol_p, Av):
        _copy1(du_out, start)
        return STATUS_CONVERGED, PATH_UNCONSTRAINED, 0, cond, 0.0
    nhot = 0
    for r in range(2 * n):
        if hot[r] != 0:
            nhot += 1
    if nhot > 0 and stage_equations(hot, lo, hi, N, nu, h, kind, val, origin, final):
        ok, c2 = _subproblem(A, B, gap, e0, Q, q, U, rho, h, g0, cg, wk)
        if ok:
            cand = du.reshape(n).copy()
            if _feasible(cand, lo, hi, N, nu, h, tol_p, Av):
                worst_res, scale = multipliers(gu, kind, origin, final, hot, N, nu, h, lam)
                largest = 1.0
                for r in range(2 * n):
                    if hot[r] != 0 and abs(lam[r]) > largest:
                        largest = abs(lam[r])
                right = worst_res <= tol_s * scale
                for r in range(2 * n):
                    if hot[r] != 0 and lam[r] * hot[r] < -tol_d * largest:
                        right = False
                if right:
                    _copy1(du_out, cand)
                    _copy1(wside, hot)
                    return STATUS_CONVERGED, PATH_HOT_START, 0, c2, worst_res / scale
            start = cand
    path = PATH_ACTIVE_SET
    hot_ipm = np.zeros(2 * n, np.int64)
    start_ipm = np.empty(n)
    if ipm_iter > 0:
        # the interior-point stage: its working set replaces the hot start (the
        # active-set method from the hot start first, for a few iterations, then this
        # stage cost more on every measure: docs/nmpc.md)
        count = _interior_guess(A, B, gap, e0, Q, q, U, rho, h, g0, lo, hi, start,
                                ipm_iter, deadline, iwk, hot_ipm, start_ipm, t_sub)
        if count >= 0:
            path = PATH_INTERIOR
            hot, start, nhot = hot_ipm, start_ipm, count
    status, its, cond, res = _from_start(A, B, gap, e0, Q, q, U, rho, h, g0, cg, lo, hi,
                                         start, hot, nhot, max_iter, tol_p, tol_d, tol_s,
                                         du_out, wside, deadline, wk, t_sub)
    return status, path, its, cond, res


@njit(cache=True, error_model="numpy")
def _interior_guess(A, B, gap, e0, Q, q, U, rho, h, g0, lo, hi, start, ipm_iter, deadline,
                    iwk, guess, du_ipm, longest0):
    """The interior-point stage (:func:`apc_drake.nmpc.interior.solve`, ``longest0`` its
    estimate of one iteration) from ``start``: writes the working set it suggests to
    ``guess`` and its last point to ``du_ipm``; returns the number of bounds in the
    guess (-1: its point is not finite)."""
    interior.solve(A, B, gap, e0, Q, q, U, rho, h, g0, lo, hi, start, ipm_iter, IPM_TOL,
                   du_ipm, guess, iwk, deadline, longest0)
    if not _all_finite1(du_ipm):
        return -1
    count = 0
    for r in range(guess.size):
        if guess[r] != 0:
            count += 1
    return count


@njit(cache=True, error_model="numpy")
def _from_start(A, B, gap, e0, Q, q, U, rho, h, g0, cg, lo, hi, start, hot, nhot, max_iter,
                tol_p, tol_d, tol_s, du_out, wside, deadline, wk, longest0):
    """The active-set method of :func:`solve` from ``start`` made feasible (the nearest
    point with the bounds of ``hot`` pinned, rotor by rotor, where the bounds allow it),
    with the bounds of ``hot`` tight there (``nhot`` of them; none: every bound tight
    there) as its working set.  Returns (status, iterations, cond, residual)."""
    N, nu = B.shape[0], B.shape[2]
    n = N * nu
    kind, val, origin, final = wk[0], wk[1], wk[2], wk[3]
    Av = np.empty(2 * n)
    for r in range(2 * n):
        wside[r] = 0
    x0, feasible = feasible_point(start, lo, hi, N, nu, h)
    if not feasible:
        _copy1(du_out, start)
        return STATUS_INFEASIBLE, 0, np.nan, np.nan
    if nhot > 0:
        # a start on which the hot-start bounds are tight, where the bounds allow it: the
        # point nearest the candidate with those bounds pinned, rotor by rotor (the
        # rotors' bounds are independent; a rotor whose pinned bounds leave no feasible
        # point keeps its own), so that the working set below begins with the hot start
        # (the nearest feasible point alone leaves bounds of it slack, and the method
        # added them back one step each: 21 iterations instead of 10 on a QP of the
        # saturated cell)
        lo_p = lo.copy()
        hi_p = hi.copy()
        x0p = x0
        for i in range(nu):
            for k in range(N):
                for r in (k * nu + i, n + k * nu + i):
                    if hot[r] > 0 and np.isfinite(hi[r]):
                        lo_p[r] = hi[r]
                    elif hot[r] < 0 and np.isfinite(lo[r]):
                        hi_p[r] = lo[r]
            cand_p, pinned = feasible_point(start, lo_p, hi_p, N, nu, h)
            if pinned:
                x0p = cand_p
            else:
                for k in range(N):
                    for r in (k * nu + i, n + k * nu + i):
                        lo_p[r] = lo[r]
                        hi_p[r] = hi[r]
        if _feasible(x0p, lo, hi, N, nu, h, tol_p, Av):
            x0 = x0p
    # the working set, kept independent: the hot-start rows tight at x0; without a hot
    # start, every bound tight at x0.  (The other bounds tight at x0 need not be in it:
    # one the step would cross blocks it at once and is added then.  Adding them all
    # up front cost more iterations to drop them again: 901 against 474 over the
    # recorded wall QPs each started from its solution's working set less one bound,
    # 628 against 557 over those and the saturated cell's hardest QPs; without a hot
    # start, 153 against 170 the other way.)
    a_times(x0, N, nu, h, Av)
    for sweep in range(1 if nhot > 0 else 2):
        for r in range(2 * n):
            if wside[r] != 0 or (sweep == 0 and hot[r] == 0):
                continue
            t = tol_p * max(1.0, max(abs(lo[r]) if np.isfinite(lo[r]) else 0.0,
                                     abs(hi[r]) if np.isfinite(hi[r]) else 0.0))
            side = 0
            if abs(Av[r] - hi[r]) <= t:
                side = 1
            elif abs(Av[r] - lo[r]) <= t:
                side = -1
            if side == 0:
                continue
            wside[r] = side
            if not stage_equations(wside, lo, hi, N, nu, h, kind, val, origin, final):
                wside[r] = 0
    return solve(A, B, gap, e0, Q, q, U, rho, h, g0, cg, lo, hi, x0, wside, max_iter, tol_p,
                 tol_d, tol_s, du_out, wk, deadline, longest0)


def warm_up() -> None:
    """Compile the kernels (or load them from numba's cache)."""
    N, nx, nu, h = 2, 4, 2, 0.1
    n = N * nu
    A = np.zeros((N, nx, nx))
    B = np.zeros((N, nx, nu))
    for k in range(N):
        A[k] = np.eye(nx)
        B[k, 2:, :] = h * np.eye(nu)
        B[k, 0, 0] = B[k, 1, 1] = 0.01
    gap = np.zeros((N, nx))
    e0 = np.zeros(nx)
    Cw = np.zeros((N + 1, 2, nx))
    Cw[:, 0, 0] = Cw[:, 1, 1] = 1.0
    rw = np.ones((N + 1, 2))
    Q, q = np.zeros((N + 1, nx, nx)), np.zeros((N + 1, nx))
    stage_costs(Cw, rw, Q, q)
    cg = np.zeros((N + 1, nu))
    free_thrust(A, gap, e0, 2, nu, cg)
    lo, hi = np.full(2 * n, -1.0), np.full(2 * n, 1.0)
    lo[0] = 0.5 * lo[0]
    ci, si = np.arange(nx - 1), np.array([nx - 1])
    eliminate_exogenous(A, B, gap, e0, Q, q, ci, si, np.empty((N, nx - 1, nx - 1)),
                        np.empty((N, nx - 1, nu)), np.empty((N, nx - 1)), np.empty(nx - 1),
                        np.empty((N + 1, nx - 1, nx - 1)), np.empty((N + 1, nx - 1)),
                        np.empty((N + 1, 1)))
    solve_step(A, B, gap, e0, Q, q, np.zeros((N, nu)), 1e-6, h, 2, cg, lo, hi,
               np.zeros(2 * n, np.int64), 50, 1e-8, 1e-9, 1e-8, np.zeros(n),
               np.zeros(2 * n, np.int64), np.inf, _workspace(N, nx, nu), 30,
               interior.workspace(N, nx, nu))
    all_finite(A, B, gap, e0, Cw, rw, np.zeros((N, nu)))


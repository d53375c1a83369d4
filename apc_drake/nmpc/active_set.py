"""Compiled exact refinement of the condensed QP: a primal active-set method.

Solves ``min 1/2 x' H x + g' x`` subject to ``lo <= A x <= hi`` with ``A = [A_t; I]``
(the thrust rows of eq. 6f and the rate box of eq. 6g, see :mod:`apc_drake.nmpc.qp`),
given the upper Cholesky factor ``R`` of ``H``, from a feasible point and an initial
working set (Nocedal & Wright, *Numerical Optimization*, 2nd ed., Alg. 16.3).

The equality-constrained subproblems are solved in the variables ``z = R x``, where the
Hessian is the identity: with the working rows mapped to ``w_i = R^-T a_i`` and the
factorization ``[w_1 .. w_m] = J[:, :m] T`` (``J`` orthogonal, ``T`` upper triangular),
adding or removing a row is a sequence of Givens rotations (O(n^2)), so an iteration
costs O(n^2) instead of a new factorization.

Row indices: ``0 .. m_t-1`` are the thrust rows ``A_t``, ``m_t .. m_t+n-1`` the rate
bounds on each variable.  ``A_t`` has the structure ``h * kron(tril(ones(N, N)), I_nu)``,
so products with it are cumulative sums (see :func:`_a_times`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

STATUS_CONVERGED = 0
STATUS_ITERATION_LIMIT = 1
STATUS_DEPENDENT = 2
"""The initial working set was not independent (rows were dropped) - informational."""


@njit(cache=True, error_model="numpy")
def _a_times(x, N, nu, h, out):
    """out = A x for A = [h kron(tril(ones(N,N)), I_nu); I]: cumulative thrust, then x."""
    n = N * nu
    for i in range(nu):
        acc = 0.0
        for k in range(N):
            acc += h * x[k * nu + i]
            out[k * nu + i] = acc
    for j in range(n):
        out[n + j] = x[j]


@njit(cache=True, error_model="numpy")
def _row(r, N, nu, h, out):
    """Row r of A as a dense vector."""
    n = N * nu
    out[:] = 0.0
    if r < n:
        k, i = r // nu, r % nu
        for j in range(k + 1):
            out[j * nu + i] = h
    else:
        out[r - n] = 1.0


@njit(cache=True, error_model="numpy")
def _solve_upper_t(R, b, out):
    """Solve R' y = b for upper-triangular R (forward substitution)."""
    n = R.shape[0]
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc -= R[k, i] * out[k]
        out[i] = acc / R[i, i]


@njit(cache=True, error_model="numpy")
def _solve_upper(R, b, out):
    """Solve R y = b for upper-triangular R (back substitution)."""
    n = R.shape[0]
    for i in range(n - 1, -1, -1):
        acc = b[i]
        for k in range(i + 1, n):
            acc -= R[i, k] * out[k]
        out[i] = acc / R[i, i]


@njit(cache=True, error_model="numpy")
def _givens(a, b):
    if b == 0.0:
        return 1.0, 0.0
    r = np.hypot(a, b)
    return a / r, b / r


@njit(cache=True, error_model="numpy")
def _add_row(J, T, m, w, tol):
    """Append z-space row w to the factorization (J, T[:m, :m]).  Returns False (and
    leaves the factorization unchanged) if w is dependent on the current rows."""
    n = J.shape[0]
    d = J.T @ w
    # zero d[m+1:] from the bottom with rotations of (d[j-1], d[j]), applied to J's columns
    for j in range(n - 1, m, -1):
        c, s = _givens(d[j - 1], d[j])
        if s == 0.0:
            continue
        d[j - 1] = c * d[j - 1] + s * d[j]
        d[j] = 0.0
        for r in range(n):
            a, b = J[r, j - 1], J[r, j]
            J[r, j - 1] = c * a + s * b
            J[r, j] = -s * a + c * b
    scale = 0.0
    for i in range(n):
        scale = max(scale, abs(w[i]))
    if abs(d[m]) <= tol * max(scale, 1e-300):
        return False
    for i in range(m + 1):
        T[i, m] = d[i]
    return True


@njit(cache=True, error_model="numpy")
def _remove_row(J, T, m, k):
    """Remove working row k (0 <= k < m) from the factorization (J, T[:m, :m])."""
    n = J.shape[0]
    for col in range(k, m - 1):
        for i in range(m):
            T[i, col] = T[i, col + 1]
    for i in range(m):
        T[i, m - 1] = 0.0
    # T is now upper Hessenberg in columns k..m-2: rotate rows (j, j+1)
    for j in range(k, m - 1):
        c, s = _givens(T[j, j], T[j + 1, j])
        if s == 0.0:
            continue
        for col in range(j, m - 1):
            a, b = T[j, col], T[j + 1, col]
            T[j, col] = c * a + s * b
            T[j + 1, col] = -s * a + c * b
        T[j + 1, j] = 0.0
        for r in range(n):
            a, b = J[r, j], J[r, j + 1]
            J[r, j] = c * a + s * b
            J[r, j + 1] = -s * a + c * b


@njit(cache=True, error_model="numpy")
def primal_active_set(R, g, lo, hi, N, nu, h, x0, rows0, sides0, max_iter, tol_p, tol_d):
    """Primal active-set method; see the module docstring.

    ``x0`` must satisfy every bound; ``rows0``/``sides0`` (+1 upper, -1 lower) are
    working rows tight at ``x0``.  Returns (x, rows, sides, lam, iterations, status)
    where ``lam`` are the multipliers of the final working rows (stationarity
    ``H x + g + A_W' lam = 0``; ``lam * side >= 0`` at the optimum)."""
    n = N * nu
    mt = 2 * n
    J = np.eye(n)
    T = np.zeros((n, n))
    rows = np.empty(n, np.int64)
    sides = np.empty(n, np.int64)
    inw = np.zeros(mt, np.bool_)
    m = 0
    a = np.empty(n)
    w = np.empty(n)
    status = STATUS_CONVERGED
    for q in range(rows0.size):
        if m >= n:
            break
        r = rows0[q]
        if inw[r]:
            continue
        _row(r, N, nu, h, a)
        _solve_upper_t(R, a, w)
        if _add_row(J, T, m, w, 1e-10):
            rows[m] = r
            sides[m] = sides0[q]
            inw[r] = True
            m += 1
        else:
            status = STATUS_DEPENDENT
    gt = np.empty(n)
    _solve_upper_t(R, g, gt)
    x = x0.copy()
    Ax = np.empty(mt)
    Ap = np.empty(mt)
    z = np.empty(n)
    xe = np.empty(n)
    lam = np.zeros(n)
    leaving = -1
    leaving_side = 0
    it = 0
    while it < max_iter:
        it += 1
        # equality-constrained minimizer: z = -gt + J1 s, s = T'^-1 b + J1' gt
        s = np.zeros(m)
        for i in range(m):
            r = rows[i]
            b = hi[r] if sides[i] > 0 else lo[r]
            acc = b
            for k in range(i):
                acc -= T[k, i] * s[k]
            s[i] = acc / T[i, i]
        for i in range(m):
            acc = 0.0
            for j in range(n):
                acc += J[j, i] * gt[j]
            s[i] += acc
        for j in range(n):
            acc = -gt[j]
            for i in range(m):
                acc += J[j, i] * s[i]
            z[j] = acc
        _solve_upper(R, z, xe)
        # multipliers: T lam = -s
        for i in range(m - 1, -1, -1):
            acc = -s[i]
            for k in range(i + 1, m):
                acc -= T[i, k] * lam[k]
            lam[i] = acc / T[i, i]
        pmax = 0.0
        xmax = 1.0
        for j in range(n):
            pmax = max(pmax, abs(xe[j] - x[j]))
            xmax = max(xmax, abs(x[j]))
        if pmax <= 1e-11 * xmax:
            for j in range(n):
                x[j] = xe[j]
            worst, kworst = 0.0, -1
            lmax = 1.0
            for i in range(m):
                lmax = max(lmax, abs(lam[i]))
            for i in range(m):
                v = lam[i] * sides[i]
                if v < worst:
                    worst, kworst = v, i
            if kworst < 0 or worst >= -tol_d * lmax:
                return x, rows[:m].copy(), sides[:m].copy(), lam[:m].copy(), it, status
            _remove_row(J, T, m, kworst)
            inw[rows[kworst]] = False
            leaving = rows[kworst]
            leaving_side = sides[kworst]
            for i in range(kworst, m - 1):
                rows[i] = rows[i + 1]
                sides[i] = sides[i + 1]
            m -= 1
            continue
        # step towards xe until the first blocking bound
        p = xe - x
        _a_times(x, N, nu, h, Ax)
        _a_times(p, N, nu, h, Ap)
        alpha = 1.0
        block = -1
        # a row the step moves by rounding only cannot block it (a row dependent on the
        # working rows has a.p = 0 in exact arithmetic; _add_row would refuse it and the
        # iteration would stall at alpha = 0)
        pmax = 1.0
        for j in range(n):
            if abs(p[j]) > pmax:
                pmax = abs(p[j])
        small = 1e-12 * pmax
        for r in range(mt):
            if inw[r]:
                continue
            # the bound just dropped cannot block the first step away from it; the
            # row's other bound can
            if Ap[r] > small and np.isfinite(hi[r]) and not (r == leaving and leaving_side > 0):
                t = (hi[r] - Ax[r]) / Ap[r]
            elif Ap[r] < -small and np.isfinite(lo[r]) and not (r == leaving
                                                                 and leaving_side < 0):
                t = (lo[r] - Ax[r]) / Ap[r]
            else:
                continue
            if t < alpha:
                alpha = max(t, 0.0)
                block = r
        leaving = -1
        for j in range(n):
            x[j] += alpha * p[j]
        if block >= 0 and m < n:
            _row(block, N, nu, h, a)
            _solve_upper_t(R, a, w)
            if _add_row(J, T, m, w, 1e-12):
                rows[m] = block
                sides[m] = 1 if Ap[block] > 0 else -1
                inw[block] = True
                m += 1
    return x, rows[:m].copy(), sides[:m].copy(), lam[:m].copy(), it, STATUS_ITERATION_LIMIT


@njit(cache=True, error_model="numpy")
def feasible_point(x, lo, hi, N, nu, h):
    """A point satisfying every bound, close to ``x``: node by node, each rate is clipped
    to its bounds and to what keeps the next node's thrust inside its bounds (the thrust
    rows are per rotor and cumulative, so the sweep is exact).  Returns (point, ok)."""
    n = N * nu
    out = x.copy()
    for i in range(nu):
        acc = 0.0
        for k in range(N):
            j = k * nu + i
            lower = max(lo[n + j], (lo[j] - acc) / h)
            upper = min(hi[n + j], (hi[j] - acc) / h)
            if lower > upper:
                return out, False
            v = out[j]
            if not np.isfinite(v):
                v = 0.0
            out[j] = min(max(v, lower), upper)
            acc += h * out[j]
    return out, True


def warm_up() -> None:
    """Compile the kernels (or load them from numba's cache)."""
    N, nu, h = 2, 2, 0.1
    n = N * nu
    R = np.eye(n)
    g = np.ones(n)
    lo = np.full(2 * n, -1.0)
    hi = np.full(2 * n, 1.0)
    x0, _ = feasible_point(np.zeros(n), lo, hi, N, nu, h)
    primal_active_set(R, g, lo, hi, N, nu, h, x0, np.zeros(0, np.int64), np.zeros(0, np.int64),
                      50, 1e-8, 1e-9)

"""A primal-dual interior-point method for the QP of one RTI step, on the same Riccati
recursion as the active-set method: it finds the active set when the previous step's
has changed a lot, in a number of iterations that does not grow with the change.

The QP is that of :mod:`apc_drake.nmpc.active_set` (its module docstring): the stage
costs ``Q_k``, ``q_k``, the input cost ``1/2 rho ||U_k + du_k||^2``, the dynamics
``dx_{k+1} = A_k dx_k + B_k du_k + g_k`` from ``dx_0 = e0`` and the bounds on the
stacked rows ``[A_t; I] du`` (row ``k nu + i``: the thrust of rotor ``i`` at node
``k + 1`` relative to its free response, ``h sum_{j<=k} du_{j,i}``; row ``n + k nu + i``:
the rate ``du_{k,i}``).  The thrusts are states integrated exactly from the rates
(``dx_{k+1}[g0 + i]`` is that row plus a constant), so every bound is a bound on one
component of one stage: the thrust rows on the states of nodes 1..N, the rate rows on
the inputs.  The barrier terms are then diagonal stage terms, and each Newton step is
one LQ problem solved by a Riccati recursion (factorized once per iteration, solved
twice: Mehrotra's predictor and corrector), as HPIPM does for the acados OCPs.

The iterates satisfy the dynamics exactly (the states are the rollout of the inputs;
each Newton step is a rollout of its own), so only the bounds' slack equations and the
reduced stationarity (the gradient with respect to the inputs through the adjoint of the
dynamics) are residuals.  Its answer is not used as it stands: the bounds whose
multiplier exceeds their slack are the working set handed to the active-set method,
which solves its equality-constrained QP exactly and verifies the KKT conditions
(:func:`apc_drake.nmpc.active_set.solve_step`, stage 3).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from apc_drake.nmpc.qp_kernels import (_chol_solve, _cholesky, _solve_rows, a_times,
                                        monotonic)

IPM_CONVERGED = 0
IPM_ITERATION_LIMIT = 1
IPM_NOT_CONVEX = 2
IPM_DEADLINE = 3

STEP_TO_BOUNDARY = 0.995
"""Fraction of the step to the boundary of the positive orthant taken (slacks and
multipliers stay positive)."""


@njit(cache=True)
def workspace(N, nx, nu):
    """The arrays of :func:`solve` for N stages of nx states and nu inputs: (P (N+1, nx,
    nx), L (N, nu, nu) the Cholesky factors of the stage Hessians, K (N, nu, nx) the
    feedback, S (N, nu, nx) = B' P A, p (N+1, nx), kf (N, nu), ddx (N+1, nx), ddu (N,
    nu), dx (N+1, nx), gx (N+1, nx), gu (N, nu), MT (N, nx + nu, nx), count (1,): the
    iterations of the last solve)."""
    return (np.zeros((N + 1, nx, nx)), np.zeros((N, nu, nu)), np.zeros((N, nu, nx)),
            np.zeros((N, nu, nx)), np.zeros((N + 1, nx)), np.zeros((N, nu)),
            np.zeros((N + 1, nx)), np.zeros((N, nu)), np.zeros((N + 1, nx)),
            np.zeros((N + 1, nx)), np.zeros((N, nu)), np.zeros((N, nx + nu, nx)),
            np.zeros(1, np.int64))


@njit(cache=True, error_model="numpy")
def _stage_matrices(A, B, MT):
    """MT_k = [A_k, B_k]' (N, nx + nu, nx): the stage's matrices in the layout of the
    factorization's products, built once per solve."""
    N, nx, nu = B.shape[0], B.shape[1], B.shape[2]
    for k in range(N):
        for a in range(nx):
            for b in range(nx):
                MT[k, b, a] = A[k, a, b]
            for s in range(nu):
                MT[k, nx + s, a] = B[k, a, s]


@njit(cache=True, error_model="numpy")
def _factorize(MT, Q, rho, g0, D, P, L, K, S):
    """The Riccati factorization of the LQ problem with stage Hessians ``Q_k`` plus the
    barrier diagonal ``D`` (2n) on the thrust states of nodes 1..N and ``rho I`` plus it
    on the inputs (``MT`` from :func:`_stage_matrices`): cost-to-go ``P``, the Cholesky
    factors ``L`` of ``R_k = rho I + D_u + B' P B``, ``S_k = B' P A`` and the feedback
    ``K_k = -R_k^-1 S_k``.  False if a stage Hessian is not numerically positive
    definite."""
    N, m, nx = MT.shape
    nu = m - nx
    n = N * nu
    YT = np.empty((m, nx))
    Z = np.empty((m, m))
    R = np.empty((nu, nu))
    W = np.empty((nu, nx))
    for a in range(nx):
        for b in range(nx):
            P[N, a, b] = Q[N, a, b]
    for i in range(nu):
        P[N, g0 + i, g0 + i] += D[(N - 1) * nu + i]
    for k in range(N - 1, -1, -1):
        Mk = MT[k]
        np.dot(Mk, P[k + 1], YT)          # (P M)' (P symmetric)
        np.dot(Mk, YT.T, Z)               # M' P M = [A'PA, A'PB; B'PA, B'PB]
        for s in range(nu):
            for t in range(nu):
                R[s, t] = Z[nx + s, nx + t]
            R[s, s] += rho + D[n + k * nu + s]
            for b in range(nx):
                S[k, s, b] = Z[nx + s, b]
        Lk = L[k]
        if not _cholesky(R, nu, Lk):
            return False
        # W = L^-1 S, K = -L^-T W
        for s in range(nu):
            for b in range(nx):
                W[s, b] = S[k, s, b]
        Kk = K[k]
        _solve_rows(Lk, nu, W, Kk)
        for s in range(nu):
            for b in range(nx):
                Kk[s, b] = -Kk[s, b]
        # P_k = Q_k + D_x + A' P A - W' W  (= ... + S' K), the upper triangle mirrored
        for a in range(nx):
            for b in range(a, nx):
                acc = 0.5 * (Q[k, a, b] + Q[k, b, a] + Z[a, b] + Z[b, a])
                for s in range(nu):
                    acc -= W[s, a] * W[s, b]
                P[k, a, b] = acc
                P[k, b, a] = acc
        if k > 0:
            for i in range(nu):
                P[k, g0 + i, g0 + i] += D[(k - 1) * nu + i]
    return True


@njit(cache=True, error_model="numpy")
def _lq_solve(A, B, L, K, S, gx, gu, p, kf, ddx, ddu):
    """The Newton step of the factorized LQ problem for the stage gradients ``gx`` (N+1,
    nx) and ``gu`` (N, nu): the backward vector recursion, then the rollout from
    ``ddx_0 = 0``.  Writes ``ddx`` and ``ddu``."""
    N, nx, nu = B.shape[0], B.shape[1], B.shape[2]
    tmp = np.empty(nu)
    zero = np.zeros(nx)
    for a in range(nx):
        p[N, a] = gx[N, a]
    for k in range(N - 1, -1, -1):
        # r = gu_k + B' p_{k+1};  kf = -R^-1 r;  p_k = gx_k + A' p_{k+1} + S' kf
        for s in range(nu):
            acc = gu[k, s]
            for a in range(nx):
                acc += B[k, a, s] * p[k + 1, a]
            tmp[s] = acc
        _chol_solve(L[k], nu, tmp)
        for s in range(nu):
            kf[k, s] = -tmp[s]
        for b in range(nx):
            acc = gx[k, b]
            for a in range(nx):
                acc += A[k, a, b] * p[k + 1, a]
            for s in range(nu):
                acc += S[k, s, b] * kf[k, s]
            p[k, b] = acc
    for a in range(nx):
        ddx[0, a] = 0.0
    for k in range(N):
        for s in range(nu):
            acc = kf[k, s]
            for a in range(nx):
                acc += K[k, s, a] * ddx[k, a]
            ddu[k, s] = acc
        _next_state(A, B, k, zero, ddx, ddu[k], ddx)


@njit(cache=True, error_model="numpy")
def _next_state(A, B, k, c, x, u, out):
    """``out[k + 1] = A_k x[k] + B_k u + c`` (``c``: the stage's gap, or zeros)."""
    nx, nu = B.shape[1], B.shape[2]
    for a in range(nx):
        acc = c[a]
        for b in range(nx):
            acc += A[k, a, b] * x[k, b]
        for s in range(nu):
            acc += B[k, a, s] * u[s]
        out[k + 1, a] = acc


@njit(cache=True, error_model="numpy")
def _rollout(A, B, gap, e0, du, dx):
    """The states ``dx`` (N+1, nx) of the inputs ``du`` (N nu) from ``dx_0 = e0``."""
    N, nx, nu = B.shape[0], B.shape[1], B.shape[2]
    for a in range(nx):
        dx[0, a] = e0[a]
    for k in range(N):
        _next_state(A, B, k, gap[k], dx, du[k * nu:(k + 1) * nu], dx)


@njit(cache=True, error_model="numpy")
def _reduced_gradient(A, B, gx, gu, out):
    """The gradient with respect to the inputs (N nu) of a function whose stage
    gradients are ``gx`` (N+1, nx) and ``gu`` (N, nu), the states eliminated by the
    dynamics (the adjoint recursion)."""
    N, nx, nu = B.shape[0], B.shape[1], B.shape[2]
    lam = gx[N].copy()
    lam_n = np.empty(nx)
    for k in range(N - 1, -1, -1):
        for s in range(nu):
            acc = gu[k, s]
            for a in range(nx):
                acc += B[k, a, s] * lam[a]
            out[k * nu + s] = acc
        for b in range(nx):
            acc = gx[k, b]
            for a in range(nx):
                acc += A[k, a, b] * lam[a]
            lam_n[b] = acc
        for b in range(nx):
            lam[b] = lam_n[b]


@njit(cache=True, error_model="numpy")
def _base_gradients(Q, q, U, rho, dx, du, gx0, gu0):
    """The cost's stage gradients at (dx, du): ``gx0 = q + Q dx`` (N+1, nx), ``gu0 =
    rho (U + du)`` (N, nu)."""
    n1, nx = q.shape
    N, nu = gu0.shape
    for k in range(n1):
        for a in range(nx):
            acc = q[k, a]
            for b in range(nx):
                acc += Q[k, a, b] * dx[k, b]
            gx0[k, a] = acc
    for k in range(N):
        for s in range(nu):
            gu0[k, s] = rho * (U[k, s] + du[k * nu + s])


@njit(cache=True, error_model="numpy")
def _add_rows(gx0, gu0, v, g0, gx, gu, N, nu):
    """Stage gradients ``gx``, ``gu``: the cost's (:func:`_base_gradients`) plus ``v``
    (2n, one entry per bound row) on the component each row bounds (the thrust rows on
    the thrust states of nodes 1..N, the rate rows on the inputs)."""
    n = N * nu
    for k in range(gx0.shape[0]):
        for a in range(gx0.shape[1]):
            gx[k, a] = gx0[k, a]
    for k in range(N):
        for s in range(nu):
            gu[k, s] = gu0[k, s] + v[n + k * nu + s]
    for r in range(n):
        gx[r // nu + 1, g0 + r % nu] += v[r]


@njit(cache=True, error_model="numpy")
def _row_terms(s_l, s_u, lam_l, lam_u, cl, cu, r_l, r_u, v):
    """The rows' terms of the Newton step's gradient: ``-lam_l - (cl - lam_l r_l) / s_l
    + lam_u + (cu - lam_u r_u) / s_u`` (a bound that does not exist has slack 0)."""
    for r in range(v.size):
        acc = 0.0
        if s_l[r] > 0.0:
            acc -= lam_l[r] + (cl[r] - lam_l[r] * r_l[r]) / s_l[r]
        if s_u[r] > 0.0:
            acc += lam_u[r] + (cu[r] - lam_u[r] * r_u[r]) / s_u[r]
        v[r] = acc


@njit(cache=True, error_model="numpy")
def solve(A, B, gap, e0, Q, q, U, rho, h, g0, lo, hi, du0, max_iter, tol, du_out,
          side_out, wk, deadline, longest0=0.0):
    """Mehrotra's predictor-corrector method for the QP (module docstring) from the
    inputs ``du0`` (n; need not satisfy the bounds); ``wk`` from :func:`workspace`.
    Writes the last iterate to ``du_out`` and the working set it suggests to
    ``side_out`` (2n: +1 upper, -1 lower, 0 neither: a bound whose multiplier exceeds
    its slack).  Converged (:data:`IPM_CONVERGED`): complementarity, the slack
    residuals and the reduced stationarity each below ``tol`` relative to their scale.
    When one more iteration, as long as the longest so far (at least ``longest0`` s, the
    estimate before the first), would end past ``deadline`` (the clock of
    :func:`apc_drake.nmpc.qp_kernels.monotonic`; ``inf``: none), it stops
    (:data:`IPM_DEADLINE`).  A stage Hessian that is not numerically positive definite
    (the barrier terms of bounds met exactly grow without limit) stops it with the last
    iterate (:data:`IPM_NOT_CONVEX`).  Returns (status, iterations)."""
    P, L, K, S, p, kf, ddx, ddu, dx, gx, gu, MT, count = wk
    N, nu = B.shape[0], B.shape[2]
    n = N * nu
    m2 = 2 * n
    du = du0.copy()
    z = np.empty(m2)
    dz = np.empty(m2)
    s_l = np.zeros(m2)          # slack of the lower bound (0: no such bound)
    s_u = np.zeros(m2)
    lam_l = np.zeros(m2)
    lam_u = np.zeros(m2)
    r_l = np.zeros(m2)
    r_u = np.zeros(m2)
    cl = np.zeros(m2)
    cu = np.zeros(m2)
    D = np.zeros(m2)
    ds_l = np.zeros(m2)
    ds_u = np.zeros(m2)
    dl_l = np.zeros(m2)
    dl_u = np.zeros(m2)
    g = np.empty(n)
    v = np.zeros(m2)
    gx0 = np.empty_like(gx)
    gu0 = np.empty_like(gu)
    _stage_matrices(A, B, MT)
    _rollout(A, B, gap, e0, du, dx)
    a_times(du, N, nu, h, z)
    # start: slacks at least a tenth of the box's width (of 1 for a one-sided bound),
    # multipliers 1 (in the units of the cost's gradient per unit of the row; a start
    # centred on s lam = 10 left the active-set method more iterations on the recorded
    # wall QPs solved cold: 5 against 2 after 14 iterations, docs/nmpc.md)
    nb = 0
    for r in range(m2):
        fl, fu = np.isfinite(lo[r]), np.isfinite(hi[r])
        width = hi[r] - lo[r] if (fl and fu) else 1.0
        floor = max(0.1 * width, 1e-8)
        if fl:
            s_l[r] = max(z[r] - lo[r], floor)
            lam_l[r] = 1.0
            nb += 1
        if fu:
            s_u[r] = max(hi[r] - z[r], floor)
            lam_u[r] = 1.0
            nb += 1
    if nb == 0:
        nb = 1
    # scales of the convergence test
    zscale = 1.0
    for r in range(m2):
        if np.isfinite(lo[r]):
            zscale = max(zscale, abs(lo[r]))
        if np.isfinite(hi[r]):
            zscale = max(zscale, abs(hi[r]))
    status = IPM_ITERATION_LIMIT
    it = 0
    timed = deadline < np.inf
    t_last = monotonic() if timed else 0.0
    longest = longest0
    for it in range(1, max_iter + 1):
        if timed:
            now = monotonic()
            longest = max(longest, now - t_last)
            t_last = now
            if now + longest > deadline:     # the next iteration would end too late
                status = IPM_DEADLINE
                it -= 1
                break
        mu = 0.0
        rp = 0.0
        for r in range(m2):
            if s_l[r] > 0.0:
                r_l[r] = z[r] - lo[r] - s_l[r]
                mu += s_l[r] * lam_l[r]
                rp = max(rp, abs(r_l[r]))
            if s_u[r] > 0.0:
                r_u[r] = hi[r] - z[r] - s_u[r]
                mu += s_u[r] * lam_u[r]
                rp = max(rp, abs(r_u[r]))
        mu /= nb
        # the cost's stage gradients at the iterate, for the convergence test and both
        # Newton steps
        _base_gradients(Q, q, U, rho, dx, du, gx0, gu0)
        lscale = 1.0
        for r in range(m2):
            lscale = max(lscale, lam_l[r], lam_u[r])
        if mu <= tol * lscale * zscale and rp <= tol * zscale:
            # the reduced stationarity of the Lagrangian (the cost's gradient, -lam_l +
            # lam_u on the rows), computed only when the cheaper tests pass
            for r in range(m2):
                v[r] = (lam_u[r] if s_u[r] > 0.0 else 0.0) - (lam_l[r] if s_l[r] > 0.0
                                                                 else 0.0)
            _add_rows(gx0, gu0, v, g0, gx, gu, N, nu)
            _reduced_gradient(A, B, gx, gu, g)
            rd = 0.0
            for j in range(n):
                rd = max(rd, abs(g[j]))
            if rd <= tol * lscale:
                status = IPM_CONVERGED
                it -= 1
                break
        # Newton matrix: the barrier diagonal
        for r in range(m2):
            d = 0.0
            if s_l[r] > 0.0:
                d += lam_l[r] / s_l[r]
            if s_u[r] > 0.0:
                d += lam_u[r] / s_u[r]
            D[r] = d
        if not _factorize(MT, Q, rho, g0, D, P, L, K, S):
            status = IPM_NOT_CONVEX
            break
        # predictor (affine): c = -s lam
        for r in range(m2):
            cl[r] = -s_l[r] * lam_l[r]
            cu[r] = -s_u[r] * lam_u[r]
        _row_terms(s_l, s_u, lam_l, lam_u, cl, cu, r_l, r_u, v)
        _add_rows(gx0, gu0, v, g0, gx, gu, N, nu)
        _lq_solve(A, B, L, K, S, gx, gu, p, kf, ddx, ddu)
        a_times(ddu.reshape(n), N, nu, h, dz)
        alpha = _directions(dz, s_l, s_u, lam_l, lam_u, r_l, r_u, cl, cu, ds_l, ds_u,
                            dl_l, dl_u)
        mu_aff = 0.0
        for r in range(m2):
            if s_l[r] > 0.0:
                mu_aff += (s_l[r] + alpha * ds_l[r]) * (lam_l[r] + alpha * dl_l[r])
            if s_u[r] > 0.0:
                mu_aff += (s_u[r] + alpha * ds_u[r]) * (lam_u[r] + alpha * dl_u[r])
        mu_aff /= nb
        sigma = (mu_aff / mu) ** 3 if mu > 0.0 else 0.0
        sigma = min(sigma, 1.0)
        # corrector: c = sigma mu - s lam - ds_aff dlam_aff
        for r in range(m2):
            if s_l[r] > 0.0:
                cl[r] = sigma * mu - s_l[r] * lam_l[r] - ds_l[r] * dl_l[r]
            if s_u[r] > 0.0:
                cu[r] = sigma * mu - s_u[r] * lam_u[r] - ds_u[r] * dl_u[r]
        _row_terms(s_l, s_u, lam_l, lam_u, cl, cu, r_l, r_u, v)
        _add_rows(gx0, gu0, v, g0, gx, gu, N, nu)
        _lq_solve(A, B, L, K, S, gx, gu, p, kf, ddx, ddu)
        a_times(ddu.reshape(n), N, nu, h, dz)
        alpha = _directions(dz, s_l, s_u, lam_l, lam_u, r_l, r_u, cl, cu, ds_l, ds_u,
                            dl_l, dl_u)
        alpha = min(1.0, STEP_TO_BOUNDARY * alpha)
        for k in range(N):
            for s in range(nu):
                du[k * nu + s] += alpha * ddu[k, s]
        for k in range(N + 1):
            for a in range(dx.shape[1]):
                dx[k, a] += alpha * ddx[k, a]
        for r in range(m2):
            z[r] += alpha * dz[r]
            if s_l[r] > 0.0:
                s_l[r] += alpha * ds_l[r]
                lam_l[r] += alpha * dl_l[r]
            if s_u[r] > 0.0:
                s_u[r] += alpha * ds_u[r]
                lam_u[r] += alpha * dl_u[r]
    for j in range(n):
        du_out[j] = du[j]
    for r in range(m2):
        side_out[r] = 0
        if s_u[r] > 0.0 and lam_u[r] > s_u[r]:
            side_out[r] = 1
        elif s_l[r] > 0.0 and lam_l[r] > s_l[r]:
            side_out[r] = -1
    count[0] = it
    return status, it


@njit(cache=True, error_model="numpy")
def _directions(dz, s_l, s_u, lam_l, lam_u, r_l, r_u, cl, cu, ds_l, ds_u, dl_l, dl_u):
    """The slack and multiplier steps of a primal step ``dz`` of the rows, and the
    largest step length keeping slacks and multipliers nonnegative (at most 1)."""
    alpha = 1.0
    for r in range(dz.size):
        if s_l[r] > 0.0:
            ds = dz[r] + r_l[r]
            dl = (cl[r] - lam_l[r] * ds) / s_l[r]
            ds_l[r] = ds
            dl_l[r] = dl
            if ds < 0.0:
                alpha = min(alpha, -s_l[r] / ds)
            if dl < 0.0:
                alpha = min(alpha, -lam_l[r] / dl)
        if s_u[r] > 0.0:
            ds = -dz[r] + r_u[r]
            dl = (cu[r] - lam_u[r] * ds) / s_u[r]
            ds_u[r] = ds
            dl_u[r] = dl
            if ds < 0.0:
                alpha = min(alpha, -s_u[r] / ds)
            if dl < 0.0:
                alpha = min(alpha, -lam_u[r] / dl)
    return alpha

"""Compiled (numba) kernels of the RTI that do not depend on the prediction model:
condensing, the forward update after a QP step, the shift of the warm start.  The
model's own kernels (RK4 with sensitivities, residuals) are generated from its
equations (:mod:`apc_drake.nmpc.codegen`)."""

from __future__ import annotations

import numpy as np
from numba import njit

from apc_drake.nmpc.active_set import free_thrust


@njit(cache=True, error_model="numpy")
def condense_into(A, B, Fx, Xg, e0, C, r, rows, sw, nu, S2, cfree, M, cvec):
    """Condense the linearized multiple-shooting problem onto the input deviations.

    With dX_0 = e0 and dX_{k+1} = A_k dX_k + B_k du_k + g_k (gaps g_k = Fx_k - Xg_{k+1}),
    every state deviation is dX_k = c_k + S_k du.  Writes the free response c_k into
    ``cfree`` (N+1, nx) and the weighted residual rows of every node,
    ``sw_i (r_k + C_k dX_k)[rows_i] = cvec + M du``, into the first (N+1) m rows of ``M``
    and ``cvec`` (m = rows.size).  Row block k of ``M`` is nonzero only in its first
    k nu columns; the other entries are never written (the caller zeroes ``M`` once).
    ``S2`` (2, nx, N nu) is workspace: S_k is kept for the current node only.
    """
    N = A.shape[0]
    nx = A.shape[1]
    m = rows.size
    for i in range(nx):
        cfree[0, i] = e0[i]
    cur = 0
    for k in range(N + 1):
        cols = k * nu
        S = S2[cur]
        # the residual rows of node k
        for i in range(m):
            ri = rows[i]
            w = sw[i]
            row = k * m + i
            acc = r[k, ri]
            for j in range(cols):
                M[row, j] = 0.0
            for p in range(nx):
                cp = C[k, ri, p]
                if cp != 0.0:
                    acc += cp * cfree[k, p]
                    for j in range(cols):
                        M[row, j] += cp * S[p, j]
            for j in range(cols):
                M[row, j] *= w
            cvec[row] = w * acc
        if k == N:
            break
        # S_{k+1} = A_k S_k, with B_k in the columns of du_k; c_{k+1} = A_k c_k + g_k
        Sn = S2[1 - cur]
        Ak = A[k]
        for i in range(nx):
            for j in range(cols):
                Sn[i, j] = 0.0
            acc = Fx[k, i] - Xg[k + 1, i]
            for p in range(nx):
                a = Ak[i, p]
                if a != 0.0:
                    acc += a * cfree[k, p]
                    for j in range(cols):
                        Sn[i, j] += a * S[p, j]
            for j in range(nu):
                Sn[i, cols + j] = B[k, i, j]
            cfree[k + 1, i] = acc
        cur = 1 - cur


@njit(cache=True, error_model="numpy")
def qp_data_into(A, Fx, Xg, x0, Ug, C, r, rows, sw, g0, tmin, tmax, rate_lo, rate_hi,
                 gap, e0, Cw, rw, cg, lo, hi):
    """The data of one RTI step's QP besides its dynamics, in one pass: the gaps
    ``gap = Fx - Xg[1:]``, ``e0 = x0 - Xg[0]``, the weighted residual rows ``Cw[k, i] =
    sw_i C[k, rows_i]`` and residuals ``rw``, the thrusts' free response ``cg`` (N+1,
    nu; :func:`apc_drake.nmpc.active_set.free_thrust`, the thrusts being the states
    ``g0 ..``), and the bounds on the stacked input deviations, ``lo``, ``hi`` (2 N nu):
    the thrust rows (eq. 6f, ``tmin - gamma_{k+1} - cg_{k+1}``, relative to the free
    response) and the rate rows (eq. 6g, ``rate_lo - U``; ``rate_lo``, ``rate_hi`` (N
    nu) the rate bounds at the guess's thrusts)."""
    N, nx = A.shape[0], A.shape[1]
    nu = Ug.shape[1]
    m = rows.size
    n = N * nu
    for k in range(N):
        for a in range(nx):
            gap[k, a] = Fx[k, a] - Xg[k + 1, a]
    for a in range(nx):
        e0[a] = x0[a] - Xg[0, a]
    for k in range(N + 1):
        for i in range(m):
            ri = rows[i]
            w = sw[i]
            rw[k, i] = w * r[k, ri]
            for a in range(nx):
                Cw[k, i, a] = w * C[k, ri, a]
    free_thrust(A, gap, e0, g0, nu, cg)
    for k in range(N):
        for i in range(nu):
            j = k * nu + i
            gam = Xg[k + 1, g0 + i] + cg[k + 1, i]
            lo[j] = tmin - gam
            hi[j] = tmax - gam
            u = Ug[k, i]
            lo[n + j] = rate_lo[j] - u
            hi[n + j] = rate_hi[j] - u


@njit(cache=True, error_model="numpy")
def forward_update(A, B, Fx, Xg, Ug, e0, du, q0, Xn, Un):
    """The trajectories after a QP step: dX_0 = e0, dX_{k+1} = A_k dX_k + B_k du_k + g_k
    (g_k = Fx_k - Xg_{k+1}), Xn = Xg + dX with the quaternion (columns q0..q0+3)
    renormalized at every node, Un = Ug + du.  The same states as ``Xg + c + S du`` of
    :func:`condense_into`, without forming S."""
    N, nx = A.shape[0], A.shape[1]
    nu = B.shape[2]
    d = np.empty(nx)
    dn = np.empty(nx)
    for i in range(nx):
        d[i] = e0[i]
    for k in range(N + 1):
        for i in range(nx):
            Xn[k, i] = Xg[k, i] + d[i]
        nq = 0.0
        for i in range(4):
            nq += Xn[k, q0 + i] * Xn[k, q0 + i]
        if nq > 0.0:            # a zero or NaN quaternion is left for the caller to reject
            nq = np.sqrt(nq)
            for i in range(4):
                Xn[k, q0 + i] /= nq
        if k == N:
            break
        for i in range(nx):
            acc = Fx[k, i] - Xg[k + 1, i]
            for p in range(nx):
                acc += A[k, i, p] * d[p]
            for j in range(nu):
                acc += B[k, i, j] * du[k * nu + j]
            dn[i] = acc
        for i in range(nx):
            d[i] = dn[i]
        for j in range(nu):
            Un[k, j] = Ug[k, j] + du[k * nu + j]


def shift_into(Xs, Us, a, stepped, q0, Xsh, Ush):
    """The warm start shifted by the fraction ``a`` of one interval (the kernel
    :func:`_shift_into`); read-only inputs (the controller's memory) are copied, so the
    kernel has one numba signature."""
    _shift_into(Xs if Xs.flags.writeable else Xs.copy(),
                Us if Us.flags.writeable else Us.copy(), float(a),
                stepped if stepped.flags.writeable else stepped.copy(), int(q0), Xsh, Ush)


@njit(cache=True, error_model="numpy")
def _shift_into(Xs, Us, a, stepped, q0, Xsh, Ush):
    """The warm start advanced by a fraction ``a`` (< 1) of a shooting interval: every
    node moves toward the next one, the last toward ``stepped`` (its one step of the
    prediction model, last input held), the quaternion (columns q0..q0+3)
    renormalized; inputs interpolated, the last one held."""
    n1, nx = Xs.shape
    N = n1 - 1
    nxt = np.empty(nx)
    for k in range(n1):
        if k < N:
            for i in range(nx):
                nxt[i] = Xs[k + 1, i]
        else:
            for i in range(nx):
                nxt[i] = stepped[i]
        for i in range(nx):
            Xsh[k, i] = (1.0 - a) * Xs[k, i] + a * nxt[i]
        nq = 0.0
        for i in range(4):
            nq += Xsh[k, q0 + i] * Xsh[k, q0 + i]
        if nq > 0.0:            # a zero or NaN quaternion is left for the caller to reject
            nq = np.sqrt(nq)
            for i in range(4):
                Xsh[k, q0 + i] /= nq
    for k in range(N):
        for j in range(Us.shape[1]):
            if k < N - 1:
                Ush[k, j] = (1.0 - a) * Us[k, j] + a * Us[k + 1, j]
            else:
                Ush[k, j] = Us[k, j]


def warm_up() -> None:
    """Compile (or load from numba's on-disk cache) every kernel of this module."""
    for nx in (22, 28):
        A, B = np.zeros((2, nx, nx)), np.zeros((2, nx, 6))
        Fx, Xg, Ug = np.zeros((2, nx)), np.zeros((3, nx)), np.zeros((2, 6))
        Fx[:, 6] = Xg[:, 6] = 1.0
        C, r = np.zeros((3, 18, nx)), np.zeros((3, 18))
        rows, sw = np.arange(12, dtype=np.int64), np.ones(12)
        M, cvec = np.zeros((3 * 12 + 12, 12)), np.zeros(3 * 12 + 12)
        condense_into(A, B, Fx, Xg, np.zeros(nx), C, r, rows, sw, 6, np.zeros((2, nx, 12)),
                      np.zeros((3, nx)), M, cvec)
        forward_update(A, B, Fx, Xg, Ug, np.zeros(nx), np.zeros(12), 6, np.empty((3, nx)),
                       np.empty((2, 6)))
        shift_into(Xg, Ug, 0.5, Xg[0].copy(), 6, np.empty((3, nx)), np.empty((2, 6)))
        qp_data_into(A, Fx, Xg, np.zeros(nx), Ug, C, r, rows, sw, 13, 0.0, 1.0,
                     np.zeros(12), np.ones(12), np.empty((2, nx)), np.empty(nx),
                     np.empty((3, 12, nx)), np.empty((3, 12)), np.empty((3, 6)),
                     np.empty(24), np.empty(24))

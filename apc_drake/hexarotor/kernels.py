"""Compiled (numba) kernels of the prediction model: eq. 2-4, one RK4 step, exact Jacobians.

These are the fast path the NMPC linearizes with, over all shooting nodes in one call.
They implement the same equations as :mod:`apc_drake.hexarotor.model` (same state
layout, same homogeneous quaternion-to-rotation form); the tests check both against
Drake AutoDiffXd.  numba is used because the NumPy version spends its time in call
overhead on 3x3 blocks (about 1.2 ms per linearization against 0.05 ms here, see
``benchmarks/bench_rti.py``).

Parameter arguments, in order: ``m`` (kg), ``J``, ``J_inv`` (3x3), ``G_f``, ``G_tau``
(3x6), ``o`` (3,) = o_BE.
"""

from __future__ import annotations

import numpy as np
from numba import njit

GRAVITY = 9.81  # duplicated from config for the compiled code; a test checks they agree


@njit(cache=True)
def _mm(A, B):
    """A @ B by explicit loops (BLAS call overhead dominates for these tiny blocks)."""
    n, k = A.shape
    m = B.shape[1]
    C = np.zeros((n, m))
    for i in range(n):
        for p in range(k):
            a = A[i, p]
            if a != 0.0:
                for j in range(m):
                    C[i, j] += a * B[p, j]
    return C


@njit(cache=True)
def _mv(A, v):
    n, k = A.shape
    out = np.zeros(n)
    for i in range(n):
        acc = 0.0
        for p in range(k):
            acc += A[i, p] * v[p]
        out[i] = acc
    return out


@njit(cache=True)
def _skew(v):
    S = np.zeros((3, 3))
    S[0, 1] = -v[2]
    S[0, 2] = v[1]
    S[1, 0] = v[2]
    S[1, 2] = -v[0]
    S[2, 0] = -v[1]
    S[2, 1] = v[0]
    return S


@njit(cache=True)
def _cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


@njit(cache=True)
def _rot(q):
    s, x, y, z = q[0], q[1], q[2], q[3]
    d = s * s - (x * x + y * y + z * z)
    R = np.empty((3, 3))
    R[0, 0] = d + 2.0 * x * x
    R[0, 1] = 2.0 * (x * y - s * z)
    R[0, 2] = 2.0 * (x * z + s * y)
    R[1, 0] = 2.0 * (y * x + s * z)
    R[1, 1] = d + 2.0 * y * y
    R[1, 2] = 2.0 * (y * z - s * x)
    R[2, 0] = 2.0 * (z * x - s * y)
    R[2, 1] = 2.0 * (z * y + s * x)
    R[2, 2] = d + 2.0 * z * z
    return R


@njit(cache=True)
def _d_rot_times(q, v, sign):
    """d(R(q) v)/dq (sign=+1) or d(R(q)^T v)/dq (sign=-1), 3x4."""
    s, r0, r1, r2 = q[0], q[1], q[2], q[3]
    v0, v1, v2 = v[0], v[1], v[2]
    out = np.empty((3, 4))
    # d/ds = 2 s v + sign 2 r x v
    out[0, 0] = 2.0 * s * v0 + sign * 2.0 * (r1 * v2 - r2 * v1)
    out[1, 0] = 2.0 * s * v1 + sign * 2.0 * (r2 * v0 - r0 * v2)
    out[2, 0] = 2.0 * s * v2 + sign * 2.0 * (r0 * v1 - r1 * v0)
    # d/dr = -2 v r^T + 2 (r.v) I + 2 r v^T - sign 2 s [v]x
    rv = r0 * v0 + r1 * v1 + r2 * v2
    r = (r0, r1, r2)
    vv = (v0, v1, v2)
    k = -sign * 2.0 * s
    for i in range(3):
        for j in range(3):
            out[i, 1 + j] = -2.0 * vv[i] * r[j] + 2.0 * r[i] * vv[j]
        out[i, 1 + i] += 2.0 * rv
    # [v]x entries
    out[0, 2] += k * -v2
    out[0, 3] += k * v1
    out[1, 1] += k * v2
    out[1, 3] += k * -v0
    out[2, 1] += k * -v1
    out[2, 2] += k * v0
    return out


@njit(cache=True)
def accelerations(x, m, J, J_inv, G_f, G_tau, o, jac, da, dwd):
    """eq. 2a, 2b at one state.  Returns (a, w_dot); with ``jac`` fills da, dwd (3x22)."""
    q = x[6:10]
    w = x[10:13]
    gamma = x[13:19]
    f = x[19:22]
    R = _rot(q)
    RT = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            RT[i, j] = R[j, i]
    RT_f = _mv(RT, f)
    Jw = _mv(J, w)
    tau = -_cross(w, Jw) + _mv(G_tau, gamma) + _cross(o, RT_f)
    w_dot = _mv(J_inv, tau)
    wo = _cross(w, o)
    a_B = _mv(G_f, gamma) / m + _cross(w_dot, o) + _cross(w, wo)
    a = _mv(R, a_B) + f / m
    a[2] -= GRAVITY
    if jac:
        So = _skew(o)
        JSo = _mm(J_inv, So)
        dwd[:, :] = 0.0
        dwd[:, 6:10] = _mm(JSo, _d_rot_times(q, f, -1.0))
        dwd[:, 10:13] = _mm(J_inv, _skew(Jw) - _mm(_skew(w), J))
        dwd[:, 13:19] = _mm(J_inv, G_tau)
        dwd[:, 19:22] = _mm(JSo, RT)
        daB = -_mm(So, dwd)
        wdoto = w[0] * o[0] + w[1] * o[1] + w[2] * o[2]
        blk = np.outer(w, o) - 2.0 * np.outer(o, w)
        for i in range(3):
            blk[i, i] += wdoto
        daB[:, 10:13] += blk
        daB[:, 13:19] += G_f / m
        da[:, :] = _mm(R, daB)
        da[:, 6:10] += _d_rot_times(q, a_B, 1.0)
        for i in range(3):
            da[i, 19 + i] += 1.0 / m
    return a, w_dot


@njit(cache=True)
def dynamics(x, u, m, J, J_inv, G_f, G_tau, o, jac, A, da, dwd):
    """xdot = f(x, u) (eq. 2-4); with ``jac`` fills A = df/dx (22x22).  ``da``, ``dwd``
    (3x22) are scratch for the acceleration Jacobians."""
    a, w_dot = accelerations(x, m, J, J_inv, G_f, G_tau, o, jac, da, dwd)
    s, r0, r1, r2 = x[6], x[7], x[8], x[9]
    w0, w1, w2 = x[10], x[11], x[12]
    xdot = np.zeros(22)
    xdot[0:3] = x[3:6]
    xdot[3:6] = a
    # eq. 2c: qdot = 1/2 q ⊗ [0, w]
    xdot[6] = -0.5 * (r0 * w0 + r1 * w1 + r2 * w2)
    xdot[7] = 0.5 * (s * w0 + r1 * w2 - r2 * w1)
    xdot[8] = 0.5 * (s * w1 + r2 * w0 - r0 * w2)
    xdot[9] = 0.5 * (s * w2 + r0 * w1 - r1 * w0)
    xdot[10:13] = w_dot
    xdot[13:19] = u                                               # eq. 3 (f_dot = 0, eq. 4)
    if jac:
        A[:, :] = 0.0
        for i in range(3):
            A[i, 3 + i] = 1.0
        A[3:6, :] = da
        A[10:13, :] = dwd
        A[6, 7], A[6, 8], A[6, 9] = -0.5 * w0, -0.5 * w1, -0.5 * w2
        A[6, 10], A[6, 11], A[6, 12] = -0.5 * r0, -0.5 * r1, -0.5 * r2
        A[7, 6], A[8, 6], A[9, 6] = 0.5 * w0, 0.5 * w1, 0.5 * w2
        # d(r x w)/dr = -[w]x, d(r x w)/dw = [r]x
        A[7, 8], A[7, 9] = 0.5 * w2, -0.5 * w1
        A[8, 7], A[8, 9] = -0.5 * w2, 0.5 * w0
        A[9, 7], A[9, 8] = 0.5 * w1, -0.5 * w0
        A[7, 10], A[7, 11], A[7, 12] = 0.5 * s, -0.5 * r2, 0.5 * r1
        A[8, 10], A[8, 11], A[8, 12] = 0.5 * r2, 0.5 * s, -0.5 * r0
        A[9, 10], A[9, 11], A[9, 12] = -0.5 * r1, 0.5 * r0, 0.5 * s
    return xdot


@njit(cache=True)
def rk4_steps(Xs, Us, h, m, J, J_inv, G_f, G_tau, o, jac, Xn, Ax, Bu):
    """One RK4 step (input held) per row, then quaternion renormalization.

    Fills Xn (n,22) and, with ``jac``, Ax (n,22,22) = dXn/dx and Bu (n,22,6) = dXn/du,
    including the derivative of the normalization.
    """
    n = Xs.shape[0]
    I = np.eye(22)
    Bc = np.zeros((22, 6))
    for i in range(6):
        Bc[13 + i, i] = 1.0
    A1 = np.empty((22, 22))
    A2 = np.empty((22, 22))
    A3 = np.empty((22, 22))
    A4 = np.empty((22, 22))
    da = np.empty((3, 22))
    dwd = np.empty((3, 22))
    for k in range(n):
        x = Xs[k].copy()
        u = Us[k].copy()
        k1 = dynamics(x, u, m, J, J_inv, G_f, G_tau, o, jac, A1, da, dwd)
        k2 = dynamics(x + 0.5 * h * k1, u, m, J, J_inv, G_f, G_tau, o, jac, A2, da, dwd)
        k3 = dynamics(x + 0.5 * h * k2, u, m, J, J_inv, G_f, G_tau, o, jac, A3, da, dwd)
        k4 = dynamics(x + h * k3, u, m, J, J_inv, G_f, G_tau, o, jac, A4, da, dwd)
        xn = x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        q = xn[6:10].copy()
        nq = np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        qh = q / nq
        xn[6:10] = qh
        Xn[k] = xn
        if jac:
            dk1x = A1
            dk2x = _mm(A2, I + 0.5 * h * dk1x)
            dk3x = _mm(A3, I + 0.5 * h * dk2x)
            dk4x = _mm(A4, I + h * dk3x)
            dk1u = Bc
            dk2u = 0.5 * h * _mm(A2, dk1u) + Bc
            dk3u = 0.5 * h * _mm(A3, dk2u) + Bc
            dk4u = h * _mm(A4, dk3u) + Bc
            Ak = I + h / 6.0 * (dk1x + 2.0 * dk2x + 2.0 * dk3x + dk4x)
            Bk = h / 6.0 * (dk1u + 2.0 * dk2u + 2.0 * dk3u + dk4u)
            Nq = (np.eye(4) - np.outer(qh, qh)) / nq   # d(q/|q|)/dq
            Ak[6:10, :] = _mm(Nq, Ak[6:10, :])
            Bk[6:10, :] = _mm(Nq, Bk[6:10, :])
            Ax[k] = Ak
            Bu[k] = Bk


@njit(cache=True)
def accelerations_batch(Xs, m, J, J_inv, G_f, G_tau, o, jac, a_out, wd_out, da_out, dwd_out):
    """eq. 2a/2b for every row; fills a_out, wd_out (n,3) and, with ``jac``, (n,3,22)."""
    da = np.empty((3, 22))
    dwd = np.empty((3, 22))
    for k in range(Xs.shape[0]):
        a, wd = accelerations(Xs[k].copy(), m, J, J_inv, G_f, G_tau, o, jac, da, dwd)
        a_out[k] = a
        wd_out[k] = wd
        if jac:
            da_out[k] = da
            dwd_out[k] = dwd


@njit(cache=True)
def condense(A, B, gaps, e0, C, r, nu):
    """Condense the linearized multiple-shooting problem onto the input deviations.

    With dX_0 = e0 and dX_{k+1} = A_k dX_k + B_k du_k + gaps_k, every state deviation
    is dX_k = c_k + S_k du.  Returns (S (N+1, nx, N nu), c (N+1, nx), L, l) where the
    stacked weighted residual is l + L du (L = C_k S_k row blocks, l = r_k + C_k c_k).
    """
    N = A.shape[0]
    nx = A.shape[1]
    nU = N * nu
    m = C.shape[1]
    S = np.zeros((N + 1, nx, nU))
    c = np.empty((N + 1, nx))
    c[0] = e0
    for k in range(N):
        cols = k * nu
        Ak = A[k]
        for i in range(nx):
            for p in range(nx):
                a = Ak[i, p]
                if a != 0.0:
                    for j in range(cols):
                        S[k + 1, i, j] += a * S[k, p, j]
        S[k + 1, :, cols:cols + nu] = B[k]
        c[k + 1] = gaps[k]
        for i in range(nx):
            acc = 0.0
            for p in range(nx):
                acc += Ak[i, p] * c[k, p]
            c[k + 1, i] += acc
    L = np.zeros(((N + 1) * m, nU))
    l = np.empty((N + 1) * m)
    for k in range(N + 1):
        cols = k * nu
        for i in range(m):
            row = k * m + i
            acc = r[k, i]
            for p in range(nx):
                cp = C[k, i, p]
                if cp != 0.0:
                    acc += cp * c[k, p]
                    for j in range(cols):
                        L[row, j] += cp * S[k, p, j]
            l[row] = acc
    return S, c, L, l


@njit(cache=True)
def residuals(Xs, refs, m, J, J_inv, G_f, G_tau, o, need_acc, use_imp, A_dd, B_dd, jac, r, C):
    """Eq. 8 residual of every node into r (n,18) and, with ``jac``, its Jacobian into C
    (n,18,nx).  Rows: position, velocity, acceleration, attitude, angular velocity,
    angular acceleration errors.  With ``use_imp`` the impedance state chi sits at
    columns 22..27 and delta_ddot = A_dd chi + B_dd f (eq. 5).  Reference rows (19):
    [p, v, a, q, w, w_dot]."""
    n = Xs.shape[0]
    da = np.zeros((3, 22))
    dwd = np.zeros((3, 22))
    if jac:
        C[:, :, :] = 0.0
    for k in range(n):
        x = Xs[k]
        ref = refs[k]
        if need_acc:
            a, wd = accelerations(x[:22].copy(), m, J, J_inv, G_f, G_tau, o, jac, da, dwd)
        else:
            a = np.zeros(3)
            wd = np.zeros(3)
        for i in range(3):
            r[k, i] = x[i] - ref[i]
            r[k, 3 + i] = x[3 + i] - ref[3 + i]
            r[k, 6 + i] = a[i] - ref[6 + i]
            r[k, 12 + i] = x[10 + i] - ref[13 + i]
            r[k, 15 + i] = wd[i] - ref[16 + i]
        # attitude: e = 2 sign(w_e) vec(q_ref* ⊗ q), linear in q for a fixed sign
        cs, cx, cy, cz = ref[9], -ref[10], -ref[11], -ref[12]
        s, qx, qy, qz = x[6], x[7], x[8], x[9]
        we = cs * s - cx * qx - cy * qy - cz * qz
        sign = -2.0 if we < 0.0 else 2.0
        r[k, 9] = sign * (cs * qx + cx * s + cy * qz - cz * qy)
        r[k, 10] = sign * (cs * qy - cx * qz + cy * s + cz * qx)
        r[k, 11] = sign * (cs * qz + cx * qy - cy * qx + cz * s)
        if use_imp:
            for i in range(3):
                dd = 0.0
                for j in range(6):
                    dd += A_dd[i, j] * x[22 + j]
                for j in range(3):
                    dd += B_dd[i, j] * x[19 + j]
                r[k, i] -= x[22 + i]
                r[k, 3 + i] -= x[25 + i]
                r[k, 6 + i] -= dd
        if not jac:
            continue
        for i in range(3):
            C[k, i, i] = 1.0
            C[k, 3 + i, 3 + i] = 1.0
            C[k, 12 + i, 10 + i] = 1.0
        if need_acc:
            C[k, 6:9, 0:22] = da
            C[k, 15:18, 0:22] = dwd
        # rows of the left-multiplication matrix L(q_ref*), times the sign
        C[k, 9, 6], C[k, 9, 7], C[k, 9, 8], C[k, 9, 9] = sign * cx, sign * cs, -sign * cz, sign * cy
        C[k, 10, 6], C[k, 10, 7], C[k, 10, 8], C[k, 10, 9] = sign * cy, sign * cz, sign * cs, -sign * cx
        C[k, 11, 6], C[k, 11, 7], C[k, 11, 8], C[k, 11, 9] = sign * cz, -sign * cy, sign * cx, sign * cs
        if use_imp:
            for i in range(3):
                C[k, i, 22 + i] = -1.0
                C[k, 3 + i, 25 + i] = -1.0
                for j in range(6):
                    C[k, 6 + i, 22 + j] -= A_dd[i, j]
                for j in range(3):
                    C[k, 6 + i, 19 + j] -= B_dd[i, j]


def warm_up() -> None:
    """Compile (or load from numba's on-disk cache) every kernel, so that the first
    control step does not pay for it.  About 20 s the very first time, then milliseconds."""
    J = np.eye(3)
    G = np.ones((3, 6))
    o = np.array([0.4, 0.0, 0.0])
    Xs = np.zeros((2, 22))
    Xs[:, 6] = 1.0
    Us = np.zeros((2, 6))
    Xn, Ax, Bu = np.empty((2, 22)), np.empty((2, 22, 22)), np.empty((2, 22, 6))
    rk4_steps(Xs, Us, 0.1, 1.0, J, J, G, G, o, True, Xn, Ax, Bu)
    a, wd, da, dwd = np.empty((2, 3)), np.empty((2, 3)), np.empty((2, 3, 22)), np.empty((2, 3, 22))
    accelerations_batch(Xs, 1.0, J, J, G, G, o, True, a, wd, da, dwd)
    for nx in (22, 28):
        X = np.zeros((3, nx))
        X[:, 6] = 1.0
        refs = np.zeros((3, 19))
        refs[:, 9] = 1.0
        r, C = np.empty((3, 18)), np.empty((3, 18, nx))
        residuals(X, refs, 1.0, J, J, G, G, o, True, nx == 28, np.zeros((3, 6)), np.zeros((3, 3)),
                  True, r, C)
        condense(np.zeros((2, nx, nx)), np.zeros((2, nx, 6)), np.zeros((2, nx)), np.zeros(nx),
                 np.zeros((3, 12, nx)), np.zeros((3, 12)), 6)

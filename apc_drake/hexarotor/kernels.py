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
    s, r = q[0], q[1:4]
    R = 2.0 * np.outer(r, r) + 2.0 * s * _skew(r)
    d = s * s - (r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    for i in range(3):
        R[i, i] += d
    return R


@njit(cache=True)
def _d_rot_times(q, v, sign):
    """d(R(q) v)/dq (sign=+1) or d(R(q)^T v)/dq (sign=-1), 3x4."""
    s, r = q[0], q[1:4]
    out = np.empty((3, 4))
    out[:, 0] = 2.0 * s * v + sign * 2.0 * _cross(r, v)
    rv = r[0] * v[0] + r[1] * v[1] + r[2] * v[2]
    blk = -2.0 * np.outer(v, r) + 2.0 * np.outer(r, v) - sign * 2.0 * s * _skew(v)
    for i in range(3):
        blk[i, i] += 2.0 * rv
    out[:, 1:4] = blk
    return out


@njit(cache=True)
def accelerations(x, m, J, J_inv, G_f, G_tau, o, jac, da, dwd):
    """eq. 2a, 2b at one state.  Returns (a, w_dot); with ``jac`` fills da, dwd (3x22)."""
    q = x[6:10]
    w = x[10:13]
    gamma = x[13:19]
    f = x[19:22]
    R = _rot(q)
    RT = R.T.copy()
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
def dynamics(x, u, m, J, J_inv, G_f, G_tau, o, jac, A):
    """xdot = f(x, u) (eq. 2-4); with ``jac`` fills A = df/dx (22x22)."""
    da = np.empty((3, 22))
    dwd = np.empty((3, 22))
    a, w_dot = accelerations(x, m, J, J_inv, G_f, G_tau, o, jac, da, dwd)
    s = x[6]
    r = x[7:10]
    w = x[10:13]
    xdot = np.zeros(22)
    xdot[0:3] = x[3:6]
    xdot[3:6] = a
    xdot[6] = -0.5 * (r[0] * w[0] + r[1] * w[1] + r[2] * w[2])   # eq. 2c
    xdot[7:10] = 0.5 * (s * w + _cross(r, w))
    xdot[10:13] = w_dot
    xdot[13:19] = u                                               # eq. 3 (f_dot = 0, eq. 4)
    if jac:
        A[:, :] = 0.0
        for i in range(3):
            A[i, 3 + i] = 1.0
        A[3:6, :] = da
        A[10:13, :] = dwd
        A[6, 7:10] = -0.5 * w
        A[6, 10:13] = -0.5 * r
        A[7:10, 6] = 0.5 * w
        A[7:10, 7:10] = -0.5 * _skew(w)
        blk = 0.5 * _skew(r)
        for i in range(3):
            blk[i, i] += 0.5 * s
        A[7:10, 10:13] = blk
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
    for k in range(n):
        x = Xs[k].copy()
        u = Us[k].copy()
        k1 = dynamics(x, u, m, J, J_inv, G_f, G_tau, o, jac, A1)
        k2 = dynamics(x + 0.5 * h * k1, u, m, J, J_inv, G_f, G_tau, o, jac, A2)
        k3 = dynamics(x + 0.5 * h * k2, u, m, J, J_inv, G_f, G_tau, o, jac, A3)
        k4 = dynamics(x + h * k3, u, m, J, J_inv, G_f, G_tau, o, jac, A4)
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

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


@njit(cache=True, error_model="numpy")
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


@njit(cache=True, error_model="numpy")
def _mm_into(A, B, C):
    """C = A @ B (C preallocated), skipping the zeros of A."""
    n, k = A.shape
    m = B.shape[1]
    for i in range(n):
        for j in range(m):
            C[i, j] = 0.0
        for p in range(k):
            a = A[i, p]
            if a != 0.0:
                for j in range(m):
                    C[i, j] += a * B[p, j]


@njit(cache=True, error_model="numpy")
def _mm_rows_into(A, B, C, nr):
    """The first ``nr`` rows of C = A @ B for A and B whose rows from ``nr`` on are zero
    (so the inner index stops at ``nr`` too), skipping the zeros of A."""
    m = B.shape[1]
    for i in range(nr):
        for j in range(m):
            C[i, j] = 0.0
        for p in range(nr):
            a = A[i, p]
            if a != 0.0:
                for j in range(m):
                    C[i, j] += a * B[p, j]


@njit(cache=True, error_model="numpy")
def _mv(A, v):
    n, k = A.shape
    out = np.zeros(n)
    for i in range(n):
        acc = 0.0
        for p in range(k):
            acc += A[i, p] * v[p]
        out[i] = acc
    return out


@njit(cache=True, error_model="numpy")
def _skew(v):
    S = np.zeros((3, 3))
    S[0, 1] = -v[2]
    S[0, 2] = v[1]
    S[1, 0] = v[2]
    S[1, 2] = -v[0]
    S[2, 0] = -v[1]
    S[2, 1] = v[0]
    return S


@njit(cache=True, error_model="numpy")
def _cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


@njit(cache=True, error_model="numpy")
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


@njit(cache=True, error_model="numpy")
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


@njit(cache=True, error_model="numpy")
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


@njit(cache=True, error_model="numpy")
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


@njit(cache=True, error_model="numpy")
def _d_rot_times_into(q, v, sign, out):
    """In-place :func:`_d_rot_times`."""
    s, r0, r1, r2 = q[0], q[1], q[2], q[3]
    v0, v1, v2 = v[0], v[1], v[2]
    out[0, 0] = 2.0 * s * v0 + sign * 2.0 * (r1 * v2 - r2 * v1)
    out[1, 0] = 2.0 * s * v1 + sign * 2.0 * (r2 * v0 - r0 * v2)
    out[2, 0] = 2.0 * s * v2 + sign * 2.0 * (r0 * v1 - r1 * v0)
    rv = r0 * v0 + r1 * v1 + r2 * v2
    k = -sign * 2.0 * s
    out[0, 1] = -2.0 * v0 * r0 + 2.0 * r0 * v0 + 2.0 * rv
    out[0, 2] = -2.0 * v0 * r1 + 2.0 * r0 * v1 - k * v2
    out[0, 3] = -2.0 * v0 * r2 + 2.0 * r0 * v2 + k * v1
    out[1, 1] = -2.0 * v1 * r0 + 2.0 * r1 * v0 + k * v2
    out[1, 2] = -2.0 * v1 * r1 + 2.0 * r1 * v1 + 2.0 * rv
    out[1, 3] = -2.0 * v1 * r2 + 2.0 * r1 * v2 - k * v0
    out[2, 1] = -2.0 * v2 * r0 + 2.0 * r2 * v0 - k * v1
    out[2, 2] = -2.0 * v2 * r1 + 2.0 * r2 * v1 + k * v0
    out[2, 3] = -2.0 * v2 * r2 + 2.0 * r2 * v2 + 2.0 * rv


@njit(cache=True, error_model="numpy")
def accelerations_into(x, m, J, J_inv, G_f, G_tau, o, jac, a, wd, da, dwd, R, D34, T3):
    """Allocation-free eq. 2a/2b: writes a, wd (3) and, with ``jac``, da, dwd (3x22).
    Scratch: R (3x3), D34 (3x4), T3 (3x3)."""
    q0, q1, q2, q3 = x[6], x[7], x[8], x[9]
    w0, w1, w2 = x[10], x[11], x[12]
    f0, f1, f2 = x[19], x[20], x[21]
    o0, o1, o2 = o[0], o[1], o[2]
    d = q0 * q0 - (q1 * q1 + q2 * q2 + q3 * q3)
    R[0, 0] = d + 2.0 * q1 * q1
    R[0, 1] = 2.0 * (q1 * q2 - q0 * q3)
    R[0, 2] = 2.0 * (q1 * q3 + q0 * q2)
    R[1, 0] = 2.0 * (q2 * q1 + q0 * q3)
    R[1, 1] = d + 2.0 * q2 * q2
    R[1, 2] = 2.0 * (q2 * q3 - q0 * q1)
    R[2, 0] = 2.0 * (q3 * q1 - q0 * q2)
    R[2, 1] = 2.0 * (q3 * q2 + q0 * q1)
    R[2, 2] = d + 2.0 * q3 * q3
    # R^T f
    g0 = R[0, 0] * f0 + R[1, 0] * f1 + R[2, 0] * f2
    g1 = R[0, 1] * f0 + R[1, 1] * f1 + R[2, 1] * f2
    g2 = R[0, 2] * f0 + R[1, 2] * f1 + R[2, 2] * f2
    Jw0 = J[0, 0] * w0 + J[0, 1] * w1 + J[0, 2] * w2
    Jw1 = J[1, 0] * w0 + J[1, 1] * w1 + J[1, 2] * w2
    Jw2 = J[2, 0] * w0 + J[2, 1] * w1 + J[2, 2] * w2
    # tau = -w x Jw + G_tau gamma + o x R^T f
    t0 = -(w1 * Jw2 - w2 * Jw1) + (o1 * g2 - o2 * g1)
    t1 = -(w2 * Jw0 - w0 * Jw2) + (o2 * g0 - o0 * g2)
    t2 = -(w0 * Jw1 - w1 * Jw0) + (o0 * g1 - o1 * g0)
    fb0 = 0.0
    fb1 = 0.0
    fb2 = 0.0
    for j in range(6):
        gj = x[13 + j]
        t0 += G_tau[0, j] * gj
        t1 += G_tau[1, j] * gj
        t2 += G_tau[2, j] * gj
        fb0 += G_f[0, j] * gj
        fb1 += G_f[1, j] * gj
        fb2 += G_f[2, j] * gj
    wd0 = J_inv[0, 0] * t0 + J_inv[0, 1] * t1 + J_inv[0, 2] * t2
    wd1 = J_inv[1, 0] * t0 + J_inv[1, 1] * t1 + J_inv[1, 2] * t2
    wd2 = J_inv[2, 0] * t0 + J_inv[2, 1] * t1 + J_inv[2, 2] * t2
    wd[0], wd[1], wd[2] = wd0, wd1, wd2
    # w x o, then a_B = G_f gamma / m + wd x o + w x (w x o)
    wo0 = w1 * o2 - w2 * o1
    wo1 = w2 * o0 - w0 * o2
    wo2 = w0 * o1 - w1 * o0
    aB0 = fb0 / m + (wd1 * o2 - wd2 * o1) + (w1 * wo2 - w2 * wo1)
    aB1 = fb1 / m + (wd2 * o0 - wd0 * o2) + (w2 * wo0 - w0 * wo2)
    aB2 = fb2 / m + (wd0 * o1 - wd1 * o0) + (w0 * wo1 - w1 * wo0)
    a[0] = R[0, 0] * aB0 + R[0, 1] * aB1 + R[0, 2] * aB2 + f0 / m
    a[1] = R[1, 0] * aB0 + R[1, 1] * aB1 + R[1, 2] * aB2 + f1 / m
    a[2] = R[2, 0] * aB0 + R[2, 1] * aB1 + R[2, 2] * aB2 + f2 / m - GRAVITY
    if not jac:
        return
    # JSo = J_inv [o]x  (T3)
    for i in range(3):
        T3[i, 0] = J_inv[i, 1] * o2 - J_inv[i, 2] * o1
        T3[i, 1] = -J_inv[i, 0] * o2 + J_inv[i, 2] * o0
        T3[i, 2] = J_inv[i, 0] * o1 - J_inv[i, 1] * o0
    for i in range(3):
        for j in range(22):
            dwd[i, j] = 0.0
    # d wd / dq = JSo d(R^T f)/dq
    fv = x[19:22]
    _d_rot_times_into(x[6:10], fv, -1.0, D34)
    for i in range(3):
        for j in range(4):
            dwd[i, 6 + j] = T3[i, 0] * D34[0, j] + T3[i, 1] * D34[1, j] + T3[i, 2] * D34[2, j]
    # d wd / dw = J_inv ([Jw]x - [w]x J)
    for j in range(3):
        # column j of [Jw]x - [w]x J
        if j == 0:
            c0, c1, c2 = 0.0, Jw2, -Jw1
        elif j == 1:
            c0, c1, c2 = -Jw2, 0.0, Jw0
        else:
            c0, c1, c2 = Jw1, -Jw0, 0.0
        e0, e1, e2 = J[0, j], J[1, j], J[2, j]
        c0 -= w1 * e2 - w2 * e1
        c1 -= w2 * e0 - w0 * e2
        c2 -= w0 * e1 - w1 * e0
        for i in range(3):
            dwd[i, 10 + j] = J_inv[i, 0] * c0 + J_inv[i, 1] * c1 + J_inv[i, 2] * c2
    for i in range(3):
        for j in range(6):
            dwd[i, 13 + j] = (J_inv[i, 0] * G_tau[0, j] + J_inv[i, 1] * G_tau[1, j]
                              + J_inv[i, 2] * G_tau[2, j])
        # d wd / df = JSo R^T
        for j in range(3):
            dwd[i, 19 + j] = T3[i, 0] * R[j, 0] + T3[i, 1] * R[j, 1] + T3[i, 2] * R[j, 2]
    # daB = -[o]x dwd, plus the w and gamma terms; then da = R daB + d(R aB)/dq + I/m on f
    wdoto = w0 * o0 + w1 * o1 + w2 * o2
    for j in range(22):
        c0, c1, c2 = dwd[0, j], dwd[1, j], dwd[2, j]
        # -[o]x c = c x o
        b0 = c1 * o2 - c2 * o1
        b1 = c2 * o0 - c0 * o2
        b2 = c0 * o1 - c1 * o0
        if 10 <= j < 13:
            k = j - 10
            wk, ok = w0 if k == 0 else (w1 if k == 1 else w2), o0 if k == 0 else (o1 if k == 1 else o2)
            # blk = w o^T - 2 o w^T + (w.o) I, column k
            b0 += w0 * ok - 2.0 * o0 * wk
            b1 += w1 * ok - 2.0 * o1 * wk
            b2 += w2 * ok - 2.0 * o2 * wk
            if k == 0:
                b0 += wdoto
            elif k == 1:
                b1 += wdoto
            else:
                b2 += wdoto
        elif 13 <= j < 19:
            b0 += G_f[0, j - 13] / m
            b1 += G_f[1, j - 13] / m
            b2 += G_f[2, j - 13] / m
        da[0, j] = R[0, 0] * b0 + R[0, 1] * b1 + R[0, 2] * b2
        da[1, j] = R[1, 0] * b0 + R[1, 1] * b1 + R[1, 2] * b2
        da[2, j] = R[2, 0] * b0 + R[2, 1] * b1 + R[2, 2] * b2
    T3[0, 0], T3[0, 1], T3[0, 2] = aB0, aB1, aB2       # reuse as the a_B vector
    _d_rot_times_into(x[6:10], T3[0], 1.0, D34)
    for i in range(3):
        for j in range(4):
            da[i, 6 + j] += D34[i, j]
        da[i, 19 + i] += 1.0 / m


@njit(cache=True, error_model="numpy")
def dynamics_into(x, u, m, J, J_inv, G_f, G_tau, o, jac, xdot, A, da, dwd, a, wd, R, D34,
                  T3):
    """Allocation-free :func:`dynamics`: writes xdot (22) and, with ``jac``, A (22x22)."""
    accelerations_into(x, m, J, J_inv, G_f, G_tau, o, jac, a, wd, da, dwd, R, D34, T3)
    s, r0, r1, r2 = x[6], x[7], x[8], x[9]
    w0, w1, w2 = x[10], x[11], x[12]
    for i in range(3):
        xdot[i] = x[3 + i]
        xdot[3 + i] = a[i]
        xdot[10 + i] = wd[i]
        xdot[19 + i] = 0.0                                        # eq. 4
    xdot[6] = -0.5 * (r0 * w0 + r1 * w1 + r2 * w2)                # eq. 2c
    xdot[7] = 0.5 * (s * w0 + r1 * w2 - r2 * w1)
    xdot[8] = 0.5 * (s * w1 + r2 * w0 - r0 * w2)
    xdot[9] = 0.5 * (s * w2 + r0 * w1 - r1 * w0)
    for i in range(6):
        xdot[13 + i] = u[i]                                       # eq. 3
    if not jac:
        return
    for i in range(22):
        for j in range(22):
            A[i, j] = 0.0
    for i in range(3):
        A[i, 3 + i] = 1.0
        for j in range(22):
            A[3 + i, j] = da[i, j]
            A[10 + i, j] = dwd[i, j]
    A[6, 7], A[6, 8], A[6, 9] = -0.5 * w0, -0.5 * w1, -0.5 * w2
    A[6, 10], A[6, 11], A[6, 12] = -0.5 * r0, -0.5 * r1, -0.5 * r2
    A[7, 6], A[8, 6], A[9, 6] = 0.5 * w0, 0.5 * w1, 0.5 * w2
    A[7, 8], A[7, 9] = 0.5 * w2, -0.5 * w1
    A[8, 7], A[8, 9] = -0.5 * w2, 0.5 * w0
    A[9, 7], A[9, 8] = 0.5 * w1, -0.5 * w0
    A[7, 10], A[7, 11], A[7, 12] = 0.5 * s, -0.5 * r2, 0.5 * r1
    A[8, 10], A[8, 11], A[8, 12] = 0.5 * r2, 0.5 * s, -0.5 * r0
    A[9, 10], A[9, 11], A[9, 12] = -0.5 * r1, 0.5 * r0, 0.5 * s


@njit(cache=True, error_model="numpy")
def rk4_steps(Xs, Us, h, m, J, J_inv, G_f, G_tau, o, jac, Xn, Ax, Bu):
    """One RK4 step (input held) per row, then quaternion renormalization.

    Fills Xn (n,22) and, with ``jac``, Ax (n,22,22) = dXn/dx and Bu (n,22,6) = dXn/du,
    including the derivative of the normalization.  Ax and Bu may be larger (n,nx,nx),
    (n,nx,6) with nx >= 22: then only their robot block is written.
    """
    n = Xs.shape[0]
    D2 = np.empty((22, 22))
    D3 = np.empty((22, 22))
    D4 = np.empty((22, 22))
    Ak = np.empty((22, 22))
    E2 = np.empty((22, 6))
    E3 = np.empty((22, 6))
    E4 = np.empty((22, 6))
    Bk = np.empty((22, 6))
    Nq = np.empty((4, 4))
    col = np.empty(4)
    A1 = np.empty((22, 22))
    A2 = np.empty((22, 22))
    A3 = np.empty((22, 22))
    A4 = np.empty((22, 22))
    da = np.empty((3, 22))
    dwd = np.empty((3, 22))
    k1 = np.empty(22)
    k2 = np.empty(22)
    k3 = np.empty(22)
    k4 = np.empty(22)
    xs = np.empty(22)
    xn = np.empty(22)
    av = np.empty(3)
    wv = np.empty(3)
    Rm = np.empty((3, 3))
    D34 = np.empty((3, 4))
    T3 = np.empty((3, 3))
    qh = np.empty(4)
    for i in range(13, 22):
        for j in range(22):
            Ak[i, j] = 1.0 if i == j else 0.0
    for k in range(n):
        x = Xs[k]
        u = Us[k]
        dynamics_into(x, u, m, J, J_inv, G_f, G_tau, o, jac, k1, A1, da, dwd, av, wv, Rm, D34, T3)
        for i in range(22):
            xs[i] = x[i] + 0.5 * h * k1[i]
        dynamics_into(xs, u, m, J, J_inv, G_f, G_tau, o, jac, k2, A2, da, dwd, av, wv, Rm, D34, T3)
        for i in range(22):
            xs[i] = x[i] + 0.5 * h * k2[i]
        dynamics_into(xs, u, m, J, J_inv, G_f, G_tau, o, jac, k3, A3, da, dwd, av, wv, Rm, D34, T3)
        for i in range(22):
            xs[i] = x[i] + h * k3[i]
        dynamics_into(xs, u, m, J, J_inv, G_f, G_tau, o, jac, k4, A4, da, dwd, av, wv, Rm, D34, T3)
        for i in range(22):
            xn[i] = x[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        nq = np.sqrt(xn[6] * xn[6] + xn[7] * xn[7] + xn[8] * xn[8] + xn[9] * xn[9])
        for i in range(4):
            qh[i] = xn[6 + i] / nq
            xn[6 + i] = qh[i]
        for i in range(22):
            Xn[k, i] = xn[i]
        if jac:
            # dk2x = A2 (I + h/2 dk1x), dk3x = A3 (I + h/2 dk2x), dk4x = A4 (I + h dk3x)
            # rows 13..21 of every A (thrust and force derivatives, eq. 3-4) are zero, so
            # only the first 13 rows (and inner indices) of these products are nonzero;
            # rows 13..21 of Ak are the identity (set before the loop)
            _mm_rows_into(A2, A1, D2, 13)
            for i in range(13):
                for j in range(22):
                    D2[i, j] = A2[i, j] + 0.5 * h * D2[i, j]
            _mm_rows_into(A3, D2, D3, 13)
            for i in range(13):
                for j in range(22):
                    D3[i, j] = A3[i, j] + 0.5 * h * D3[i, j]
            _mm_rows_into(A4, D3, D4, 13)
            for i in range(13):
                for j in range(22):
                    D4[i, j] = A4[i, j] + h * D4[i, j]
                    Ak[i, j] = h / 6.0 * (A1[i, j] + 2.0 * D2[i, j] + 2.0 * D3[i, j] + D4[i, j])
                Ak[i, i] += 1.0
            # inputs only drive the thrusts: A @ Bc = A[:, 13:19]
            for i in range(22):
                for j in range(6):
                    E2[i, j] = 0.5 * h * A2[i, 13 + j]
            for j in range(6):
                E2[13 + j, j] += 1.0
            _mm_into(A3, E2, E3)
            for i in range(22):
                for j in range(6):
                    E3[i, j] *= 0.5 * h
            for j in range(6):
                E3[13 + j, j] += 1.0
            _mm_into(A4, E3, E4)
            for i in range(22):
                for j in range(6):
                    E4[i, j] *= h
            for j in range(6):
                E4[13 + j, j] += 1.0
            for i in range(22):
                for j in range(6):
                    Bk[i, j] = h / 6.0 * (2.0 * E2[i, j] + 2.0 * E3[i, j] + E4[i, j])
            for j in range(6):
                Bk[13 + j, j] += h / 6.0          # dk1u = Bc
            # the normalization q / |q|: rows 6..9 times (I - qh qh') / |q|
            for i in range(4):
                for j in range(4):
                    Nq[i, j] = ((1.0 if i == j else 0.0) - qh[i] * qh[j]) / nq
            for j in range(22):
                for i in range(4):
                    col[i] = Ak[6 + i, j]
                for i in range(4):
                    acc = 0.0
                    for p in range(4):
                        acc += Nq[i, p] * col[p]
                    Ak[6 + i, j] = acc
            for j in range(6):
                for i in range(4):
                    col[i] = Bk[6 + i, j]
                for i in range(4):
                    acc = 0.0
                    for p in range(4):
                        acc += Nq[i, p] * col[p]
                    Bk[6 + i, j] = acc
            Ax[k, :22, :22] = Ak
            Bu[k, :22, :] = Bk


@njit(cache=True, error_model="numpy")
def rollout_into(x0, Us, h, m, J, J_inv, G_f, G_tau, o, Xs):
    """The robot state rolled out from ``x0`` (22) under the inputs ``Us`` (N,6), one
    :func:`rk4_steps` step per row: fills ``Xs`` (N+1, 22)."""
    unused = np.empty((1, 1, 1))
    Xs[0] = x0
    for k in range(Us.shape[0]):
        rk4_steps(Xs[k:k + 1], Us[k:k + 1], h, m, J, J_inv, G_f, G_tau, o, False,
                  Xs[k + 1:k + 2], unused, unused)


@njit(cache=True, error_model="numpy")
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


@njit(cache=True, error_model="numpy")
def shift_into(Xs, Us, a, h, m, J, J_inv, G_f, G_tau, o, use_imp, Phi, Gamma, Xsh, Ush):
    """The warm start advanced by a fraction ``a`` (< 1) of a shooting interval: every
    node moves toward the next one, the last toward one RK4 step (last input held; the
    impedance state chi at columns 22..27 with ``Phi``, ``Gamma`` of eq. 5), quaternions
    renormalized; inputs interpolated, the last one held."""
    n1, nx = Xs.shape
    N = n1 - 1
    last = np.empty((1, 22))
    ulast = np.empty((1, 6))
    for i in range(22):
        last[0, i] = Xs[N, i]
    for j in range(6):
        ulast[0, j] = Us[N - 1, j]
    stepped = np.empty((1, 22))
    rk4_steps(last, ulast, h, m, J, J_inv, G_f, G_tau, o, False, stepped,
              np.empty((1, 22, 22)), np.empty((1, 22, 6)))
    nxt = np.empty(nx)
    for k in range(n1):
        if k < N:
            for i in range(nx):
                nxt[i] = Xs[k + 1, i]
        else:
            for i in range(22):
                nxt[i] = stepped[0, i]
            if use_imp:
                for i in range(6):
                    acc = 0.0
                    for j in range(6):
                        acc += Phi[i, j] * Xs[N, 22 + j]
                    for j in range(3):
                        acc += Gamma[i, j] * Xs[N, 19 + j]
                    nxt[22 + i] = acc
        for i in range(nx):
            Xsh[k, i] = (1.0 - a) * Xs[k, i] + a * nxt[i]
        nq = 0.0
        for i in range(4):
            nq += Xsh[k, 6 + i] * Xsh[k, 6 + i]
        if nq > 0.0:            # a zero or NaN quaternion is left for the caller to reject
            nq = np.sqrt(nq)
            for i in range(4):
                Xsh[k, 6 + i] /= nq
    for k in range(N):
        for j in range(Us.shape[1]):
            if k < N - 1:
                Ush[k, j] = (1.0 - a) * Us[k, j] + a * Us[k + 1, j]
            else:
                Ush[k, j] = Us[k, j]


@njit(cache=True, error_model="numpy")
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
        shift_into(Xg, Ug, 0.5, 0.1, 1.0, J, J, G, G, o, nx == 28, np.eye(6),
                   np.zeros((6, 3)), np.empty((3, nx)), np.empty((2, 6)))

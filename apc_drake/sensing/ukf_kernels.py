"""Compiled (numba) kernels of the error-state UKF of :mod:`apc_drake.sensing.ukf`.

The tests check them against a NumPy reference filter written from the same equations
(``tests/ukf_reference.py``), to rounding: sigma points drawn in the 15-d error space and
retracted onto the pose manifold, strapdown propagation through one IMU sample, the
attitude mean taken in the tangent space, the motion-capture update with a chi-square
gate.  Quaternions are Hamilton, w first; attitude errors act on the body side.

Return codes of :func:`ukf_update`: 1 fused, 0 rejected by the gate, -1 not finite.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

GRAVITY = 9.81  # duplicated from config for the compiled code; a test checks they agree


@njit(cache=True, error_model="numpy")
def _qmul(a, b, out):
    a0, a1, a2, a3 = a[0], a[1], a[2], a[3]
    b0, b1, b2, b3 = b[0], b[1], b[2], b[3]
    out[0] = a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3
    out[1] = a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2
    out[2] = a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1
    out[3] = a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0


@njit(cache=True, error_model="numpy")
def _qexp(phi, out):
    angle = math.sqrt(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2])
    half = 0.5 * angle
    k = math.sin(half) / angle if angle > 1e-12 else 0.5
    out[0] = math.cos(half)
    out[1] = k * phi[0]
    out[2] = k * phi[1]
    out[3] = k * phi[2]


@njit(cache=True, error_model="numpy")
def _qlog(q, out):
    s, x, y, z = q[0], q[1], q[2], q[3]
    if s < 0.0:
        s, x, y, z = -s, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    k = 2.0 * math.atan2(n, s) / n if n > 1e-12 else 2.0
    out[0] = k * x
    out[1] = k * y
    out[2] = k * z


@njit(cache=True, error_model="numpy")
def _normalize4(q):
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    for i in range(4):
        q[i] /= n


@njit(cache=True, error_model="numpy")
def _retract(x, d, out, tmp4a, tmp4b):
    for i in range(6):
        out[i] = x[i] + d[i]
    _qexp(d[6:9], tmp4a)
    _qmul(x[6:10], tmp4a, tmp4b)
    _normalize4(tmp4b)
    for i in range(4):
        out[6 + i] = tmp4b[i]
    for i in range(6):
        out[10 + i] = x[10 + i] + d[9 + i]


@njit(cache=True, error_model="numpy")
def _local(x, y, out, tmp4a, tmp4b):
    """y ⊟ x."""
    for i in range(6):
        out[i] = y[i] - x[i]
    tmp4a[0] = x[6]
    tmp4a[1] = -x[7]
    tmp4a[2] = -x[8]
    tmp4a[3] = -x[9]
    _qmul(tmp4a, y[6:10], tmp4b)
    _qlog(tmp4b, out[6:9])
    for i in range(6):
        out[9 + i] = y[10 + i] - x[10 + i]


@njit(cache=True, error_model="numpy")
def imu_step(x, gyro, accel, dt, out):
    """Strapdown propagation of one nominal state (16) over one IMU sample into out."""
    w0, w1, w2 = gyro[0] - x[10], gyro[1] - x[11], gyro[2] - x[12]
    a0, a1, a2 = accel[0] - x[13], accel[1] - x[14], accel[2] - x[15]
    s, qx, qy, qz = x[6], x[7], x[8], x[9]
    d = s * s - (qx * qx + qy * qy + qz * qz)
    # R(q) a_B (homogeneous form, unit q)
    aw0 = (d + 2 * qx * qx) * a0 + 2 * (qx * qy - s * qz) * a1 + 2 * (qx * qz + s * qy) * a2
    aw1 = 2 * (qy * qx + s * qz) * a0 + (d + 2 * qy * qy) * a1 + 2 * (qy * qz - s * qx) * a2
    aw2 = 2 * (qz * qx - s * qy) * a0 + 2 * (qz * qy + s * qx) * a1 + (d + 2 * qz * qz) * a2
    aw2 -= GRAVITY
    out[0] = x[0] + x[3] * dt + 0.5 * aw0 * dt * dt
    out[1] = x[1] + x[4] * dt + 0.5 * aw1 * dt * dt
    out[2] = x[2] + x[5] * dt + 0.5 * aw2 * dt * dt
    out[3] = x[3] + aw0 * dt
    out[4] = x[4] + aw1 * dt
    out[5] = x[5] + aw2 * dt
    phi = np.empty(3)
    phi[0], phi[1], phi[2] = w0 * dt, w1 * dt, w2 * dt
    e = np.empty(4)
    _qexp(phi, e)
    qn = np.empty(4)
    _qmul(x[6:10], e, qn)
    _normalize4(qn)
    for i in range(4):
        out[6 + i] = qn[i]
    for i in range(10, 16):
        out[i] = x[i]


@njit(cache=True, error_model="numpy")
def _cholesky(P, L):
    """Lower Cholesky factor of a symmetric P into L; a non-positive pivot is replaced by
    1e-12 (the covariance stays usable when rounding makes it slightly indefinite)."""
    n = P.shape[0]
    for j in range(n):
        acc = 0.5 * (P[j, j] + P[j, j])
        for k in range(j):
            acc -= L[j, k] * L[j, k]
        L[j, j] = math.sqrt(acc) if acc > 1e-24 else 1e-12
        for i in range(j + 1, n):
            acc = 0.5 * (P[i, j] + P[j, i])
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            L[i, j] = acc / L[j, j]
        for i in range(j):
            L[i, j] = 0.0


@njit(cache=True, error_model="numpy")
def _sigma_points(x, P, scale):
    """The 2n+1 sigma points (rows, nominal states) of (x, P)."""
    n = P.shape[0]
    L = np.zeros((n, n))
    _cholesky(P, L)
    Xs = np.empty((2 * n + 1, 16))
    for i in range(16):
        Xs[0, i] = x[i]
    d = np.empty(n)
    t4a = np.empty(4)
    t4b = np.empty(4)
    row = np.empty(16)
    for j in range(n):
        for i in range(n):
            d[i] = scale * L[i, j]
        _retract(x, d, row, t4a, t4b)
        for i in range(16):
            Xs[1 + j, i] = row[i]
        for i in range(n):
            d[i] = -d[i]
        _retract(x, d, row, t4a, t4b)
        for i in range(16):
            Xs[1 + n + j, i] = row[i]
    return Xs


@njit(cache=True, error_model="numpy")
def ukf_predict(x, P, gyro, accel, dt, wm, wc, scale, q_rates):
    """One unscented propagation over an IMU sample held for ``dt``; returns (x, P)."""
    n = P.shape[0]
    m = 2 * n + 1
    Xs = _sigma_points(x, P, scale)
    Ys = np.empty((m, 16))
    row = np.empty(16)
    for k in range(m):
        imu_step(Xs[k], gyro, accel, dt, row)
        for i in range(16):
            Ys[k, i] = row[i]
    D = np.empty((m, n))
    t4a = np.empty(4)
    t4b = np.empty(4)
    dk = np.empty(n)
    for k in range(m):
        _local(Ys[0], Ys[k], dk, t4a, t4b)
        for i in range(n):
            D[k, i] = dk[i]
    mean = np.zeros(n)
    for k in range(m):
        for i in range(n):
            mean[i] += wm[k] * D[k, i]
    x_new = np.empty(16)
    _retract(Ys[0], mean, x_new, t4a, t4b)
    P_new = np.zeros((n, n))
    for k in range(m):
        for i in range(n):
            di = D[k, i] - mean[i]
            for j in range(n):
                P_new[i, j] += wc[k] * di * (D[k, j] - mean[j])
    for i in range(n):
        P_new[i, i] += q_rates[i] * dt
    return x_new, P_new


@njit(cache=True, error_model="numpy")
def ukf_update(x, P, p_meas, q_meas, wm, wc, scale, R_meas, gate):
    """Fuse one motion-capture sample (p_WB, q_WB); returns (x, P, code)."""
    for i in range(3):
        if not np.isfinite(p_meas[i]):
            return x, P, -1
    qn = 0.0
    for i in range(4):
        if not np.isfinite(q_meas[i]):
            return x, P, -1
        qn += q_meas[i] * q_meas[i]
    qn = math.sqrt(qn)
    if qn < 0.5:
        return x, P, -1
    n = P.shape[0]
    m = 2 * n + 1
    L = np.zeros((n, n))
    _cholesky(P, L)
    Xs = _sigma_points(x, P, scale)
    conj = np.empty(4)
    conj[0], conj[1], conj[2], conj[3] = x[6], -x[7], -x[8], -x[9]
    Z = np.empty((m, 6))
    t4 = np.empty(4)
    for k in range(m):
        for i in range(3):
            Z[k, i] = Xs[k, i]
        _qmul(conj, Xs[k, 6:10], t4)
        _qlog(t4, Z[k, 3:6])
    z_mean = np.zeros(6)
    for k in range(m):
        for i in range(6):
            z_mean[i] += wm[k] * Z[k, i]
    S = R_meas.copy()
    C = np.zeros((n, 6))
    # sigma offsets in the error space: 0, +scale L[:, j], -scale L[:, j]
    dz = np.empty(6)
    for k in range(m):
        for i in range(6):
            dz[i] = Z[k, i] - z_mean[i]
        for i in range(6):
            for j in range(6):
                S[i, j] += wc[k] * dz[i] * dz[j]
        if k == 0:
            continue
        j = (k - 1) % n
        sign = 1.0 if k <= n else -1.0
        for i in range(n):
            off = sign * scale * L[i, j]
            for c in range(6):
                C[i, c] += wc[k] * off * dz[c]
    qm = np.empty(4)
    for i in range(4):
        qm[i] = q_meas[i] / qn
    nu = np.empty(6)
    for i in range(3):
        nu[i] = p_meas[i] - z_mean[i]
    _qmul(conj, qm, t4)
    lg = np.empty(3)
    _qlog(t4, lg)
    for i in range(3):
        nu[3 + i] = lg[i] - z_mean[3 + i]
    for i in range(6):
        for j in range(6):
            if not np.isfinite(S[i, j]):
                return x, P, -1
    for i in range(6):
        if not np.isfinite(nu[i]):
            return x, P, -1
    Sinv = np.empty((6, 6))
    if not _inverse(S, Sinv):
        return x, P, -1
    d2 = 0.0
    for i in range(6):
        for j in range(6):
            d2 += nu[i] * Sinv[i, j] * nu[j]
    if not (d2 <= gate):
        return x, P, 0
    # K = C S^-1, dx = K nu, P - K S K' symmetrized (loops: numba's @ and np.linalg
    # compile for seconds, for 6x6 blocks)
    K = np.zeros((n, 6))
    dx = np.zeros(n)
    for i in range(n):
        for c in range(6):
            acc = 0.0
            for l in range(6):
                acc += C[i, l] * Sinv[l, c]
            K[i, c] = acc
        for c in range(6):
            dx[i] += K[i, c] * nu[c]
    x_new = np.empty(16)
    t4b = np.empty(4)
    _retract(x, dx, x_new, t4, t4b)
    KS = np.zeros((n, 6))
    for i in range(n):
        for c in range(6):
            acc = 0.0
            for l in range(6):
                acc += K[i, l] * S[l, c]
            KS[i, c] = acc
    P_new = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for c in range(6):
                acc += KS[i, c] * K[j, c]
            P_new[i, j] = P[i, j] - acc
    for i in range(n):
        for j in range(i + 1, n):
            v = 0.5 * (P_new[i, j] + P_new[j, i])
            P_new[i, j] = v
            P_new[j, i] = v
    return x_new, P_new, 1


@njit(cache=True, error_model="numpy")
def _inverse(S, out):
    """The inverse of the small square matrix S into out (Gauss-Jordan, partial
    pivoting); False if S is singular."""
    n = S.shape[0]
    W = S.copy()
    for i in range(n):
        for j in range(n):
            out[i, j] = 1.0 if i == j else 0.0
    for c in range(n):
        p = c
        for i in range(c + 1, n):
            if abs(W[i, c]) > abs(W[p, c]):
                p = i
        if W[p, c] == 0.0:
            return False
        if p != c:
            for j in range(n):
                W[c, j], W[p, j] = W[p, j], W[c, j]
                out[c, j], out[p, j] = out[p, j], out[c, j]
        inv = 1.0 / W[c, c]
        for j in range(n):
            W[c, j] *= inv
            out[c, j] *= inv
        for i in range(n):
            if i != c:
                f = W[i, c]
                if f != 0.0:
                    for j in range(n):
                        W[i, j] -= f * W[c, j]
                        out[i, j] -= f * out[c, j]
    return True


def warm_up() -> None:
    """Compile the kernels (or load them from numba's cache)."""
    n = 15
    x = np.zeros(16)
    x[6] = 1.0
    P = np.eye(n) * 1e-4
    w = np.full(2 * n + 1, 1.0 / (2 * n + 1))
    x1, P1 = ukf_predict(x, P, np.zeros(3), np.array([0.0, 0.0, GRAVITY]), 0.002, w, w,
                         1.0, np.full(n, 1e-6))
    ukf_update(x1, P1, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), w, w, 1.0,
               np.eye(6) * 1e-6, 40.0)
    out = np.empty(16)
    imu_step(x, np.zeros(3), np.zeros(3), 0.001, out)
    state = np.zeros(STATE_SIZE)
    state[0:16] = x
    state[16:241] = P.ravel()
    state[242] = -np.inf
    mocap = np.array([1.0, 0.001, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    ukf_tick(state, 0.002, np.array([0.0, 0.0, 0.0, 0.0, 0.0, GRAVITY]), mocap, w, w, 1.0,
             np.full(n, 1e-6), np.zeros(n), np.eye(6) * 1e-6, 40.0, 10, P, 0.1)
    state.setflags(write=False)               # as the estimator reads its Context state
    estimate_at(state, 0.003, np.array([0.4, 0.0, 0.0]), np.empty(13))


STATE_SIZE = 16 + 225 + 8 + 4 + 5
"""Layout of the estimator's one state vector: nominal state x (16), covariance P (15x15
row-major), aux = [t_filter, t_mocap, held gyro (3), held accel (3)], counts
[imu_samples, imu_rejected, mocap_updates, mocap_rejected], health
[consecutive_rejections, resets, degraded, imu_stale, t_last_fused]."""
STATUS = slice(249, 256)
"""The part of the state vector that is the block's ``estimator_status`` output."""


@njit(cache=True, error_model="numpy")
def _predict_to(x, P, held, dt, wm, wc, scale, q):
    return ukf_predict(x, P, held[0:3].copy(), held[3:6].copy(), dt, wm, wc, scale, q)


@njit(cache=True, error_model="numpy")
def ukf_tick(s, t, sample, mocap, wm, wc, scale, q_rates, q_outage, R_meas, gate,
             max_rejections, P_reset, degraded_after):
    """One periodic update of the estimator block (see
    :class:`apc_drake.sensing.estimator.UkfEstimator`) on its state vector ``s``
    (:data:`STATE_SIZE`); returns the new vector.

    Health: while the held IMU sample is stale the process noise rates are
    ``q_rates + q_outage``; after ``max_rejections`` gate rejections in a row (0: never)
    the pose is re-initialized from the rejected sample and ``P`` set to ``P_reset``."""
    out = s.copy()
    x = s[0:16].copy()
    P = s[16:241].copy().reshape(15, 15)
    t_filter, t_mocap = s[241], s[242]
    held = s[243:249].copy()
    stale = s[256] > 0.5
    if t > t_filter:
        out[249] += 1.0
        finite = True
        for i in range(6):
            if not np.isfinite(sample[i]):
                finite = False
        if finite:
            for i in range(6):
                held[i] = sample[i]
            stale = False
        else:
            out[250] += 1.0
            stale = True
    q = q_rates.copy()
    if stale:
        for i in range(q.shape[0]):
            q[i] += q_outage[i]
    new_mocap = mocap[0] > 0.5 and mocap[1] > t_mocap
    if new_mocap:
        t_m = mocap[1]
        if t_filter <= t_m <= t:
            if t_m > t_filter:
                x, P = _predict_to(x, P, held, t_m - t_filter, wm, wc, scale, q)
                t_filter = t_m
        elif t > t_filter:
            x, P = _predict_to(x, P, held, t - t_filter, wm, wc, scale, q)
            t_filter = t
        p_meas = mocap[2:5].copy()
        q_meas = mocap[5:9].copy()
        x, P, code = ukf_update(x, P, p_meas, q_meas, wm, wc, scale, R_meas, gate)
        if code == 1:
            out[251] += 1.0
            out[253] = 0.0
            out[257] = t_m
        else:
            out[252] += 1.0
            if code == 0:                 # finite but outside the gate
                out[253] += 1.0
                if max_rejections > 0 and out[253] >= max_rejections:
                    qn = math.sqrt(q_meas[0] ** 2 + q_meas[1] ** 2 + q_meas[2] ** 2
                                   + q_meas[3] ** 2)
                    for i in range(3):
                        x[i] = p_meas[i]
                    for i in range(4):
                        x[6 + i] = q_meas[i] / qn
                    P = P_reset.copy()
                    out[253] = 0.0
                    out[254] += 1.0
                    out[257] = t_m
        t_mocap = t_m
    if t > t_filter:
        x, P = _predict_to(x, P, held, t - t_filter, wm, wc, scale, q)
        t_filter = t
    ok = True
    for i in range(16):
        if not np.isfinite(x[i]):
            ok = False
    for i in range(15):
        for j in range(15):
            if not np.isfinite(P[i, j]):
                ok = False
    if not ok:
        # a tick whose numbers overflowed (absurd noise settings): discarded, the
        # previous estimate holds and the filter reports itself degraded
        x = s[0:16].copy()
        P = s[16:241].copy().reshape(15, 15)
        out[257] = -np.inf
    for i in range(16):
        out[i] = x[i]
    for i in range(15):
        for j in range(15):
            out[16 + 15 * i + j] = P[i, j]
    out[241] = t_filter
    out[242] = t_mocap
    for i in range(6):
        out[243 + i] = held[i]
    out[256] = 1.0 if stale else 0.0
    out[255] = 1.0 if (stale or t - out[257] > degraded_after) else 0.0
    return out


@njit(cache=True, error_model="numpy")
def estimate_at(s, t, o_BE, out):
    """The estimator's ``estimated_state`` output (13) at time ``t`` from its state vector
    ``s``: the nominal state propagated from the last update with the held IMU sample
    (:func:`imu_step`), then moved to the tool tip as
    :func:`apc_drake.hexarotor.tool.tool_state` does (``p_WE = p_WB + R o_BE``,
    ``v_WE = v_WB + (R w_B) x (R o_BE)``, ``w_B`` = held gyro minus bias)."""
    x = np.empty(16)
    dt = t - s[241]
    if dt > 0.0:
        # copies: ``s`` is the estimator's read-only Context state, and read-only slices
        # would compile imu_step (and _qmul) once more for that type
        imu_step(s[0:16].copy(), s[243:246].copy(), s[246:249].copy(), dt, x)
    else:
        for i in range(16):
            x[i] = s[i]
    q0, q1, q2, q3 = x[6], x[7], x[8], x[9]
    nq = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    q0, q1, q2, q3 = q0 / nq, q1 / nq, q2 / nq, q3 / nq
    d = q0 * q0 - (q1 * q1 + q2 * q2 + q3 * q3)
    R = np.empty((3, 3))
    R[0, 0], R[0, 1], R[0, 2] = d + 2 * q1 * q1, 2 * (q1 * q2 - q0 * q3), 2 * (q1 * q3 + q0 * q2)
    R[1, 0], R[1, 1], R[1, 2] = 2 * (q2 * q1 + q0 * q3), d + 2 * q2 * q2, 2 * (q2 * q3 - q0 * q1)
    R[2, 0], R[2, 1], R[2, 2] = 2 * (q3 * q1 - q0 * q2), 2 * (q3 * q2 + q0 * q1), d + 2 * q3 * q3
    w = np.empty(3)
    oW = np.empty(3)
    wW = np.empty(3)
    for i in range(3):
        w[i] = s[243 + i] - x[10 + i]
    for i in range(3):
        oW[i] = R[i, 0] * o_BE[0] + R[i, 1] * o_BE[1] + R[i, 2] * o_BE[2]
        wW[i] = R[i, 0] * w[0] + R[i, 1] * w[1] + R[i, 2] * w[2]
    for i in range(3):
        out[i] = x[i] + oW[i]
    out[3] = x[3] + wW[1] * oW[2] - wW[2] * oW[1]
    out[4] = x[4] + wW[2] * oW[0] - wW[0] * oW[2]
    out[5] = x[5] + wW[0] * oW[1] - wW[1] * oW[0]
    out[6], out[7], out[8], out[9] = q0, q1, q2, q3
    for i in range(3):
        out[10 + i] = w[i]

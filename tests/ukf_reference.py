"""A NumPy reference of the error-state UKF, written from the equations independently of
the compiled kernels (apc_drake.sensing.ukf_kernels), which the tests check against it.

:class:`ReferenceUkf` is :class:`apc_drake.sensing.ukf.Ukf` (the same weights, noise and
counts) with the predict and update done here: sigma points drawn in the 15-d error
space and retracted onto the pose manifold (batched NumPy), strapdown propagation
(:func:`imu_step`), the attitude mean taken in the tangent space, the motion-capture
update with the chi-square gate.
"""

from __future__ import annotations

import numpy as np

from apc_drake.config import GRAVITY
from apc_drake.hexarotor.rotation import quat_exp, quat_log, quat_multiply, quat_to_rotation
from apc_drake.hexarotor.tool import tool_state
from apc_drake.sensing.ukf import NE, NX, Ukf, local, retract

G_W = np.array([0.0, 0.0, -GRAVITY])


def imu_step(X: np.ndarray, gyro: np.ndarray, accel: np.ndarray, dt: float) -> np.ndarray:
    """Strapdown propagation of nominal states (n,16) over one IMU sample."""
    w = gyro - X[:, 10:13]
    a_B = accel - X[:, 13:16]
    R = quat_to_rotation(X[:, 6:10])
    a_W = np.einsum("nij,nj->ni", R, a_B) + G_W
    out = X.copy()
    out[:, 0:3] += X[:, 3:6] * dt + 0.5 * a_W * dt * dt
    out[:, 3:6] += a_W * dt
    q = quat_multiply(X[:, 6:10], quat_exp(w * dt))
    out[:, 6:10] = q / np.linalg.norm(q, axis=1, keepdims=True)
    return out


class ReferenceUkf(Ukf):
    """The filter of :class:`apc_drake.sensing.ukf.Ukf`, predict and update in NumPy."""

    def _sigma_offsets(self) -> np.ndarray:
        P = 0.5 * (self.P + self.P.T)
        try:
            L = np.linalg.cholesky(P)
        except np.linalg.LinAlgError:
            w, V = np.linalg.eigh(P)
            L = V * np.sqrt(np.maximum(w, 1e-12))
        D = self._scale * L.T           # rows: sigma directions
        return np.vstack([np.zeros(NE), D, -D])

    def predict(self, samples) -> int:
        used = 0
        for dt, gyro, accel in samples:
            gyro, accel = np.array(gyro, float), np.array(accel, float)
            if not (np.isfinite(dt) and dt > 0 and np.all(np.isfinite(gyro))
                    and np.all(np.isfinite(accel))):
                self.stats.imu_rejected += 1
                continue
            Xs = imu_step(retract(self.x[None, :], self._sigma_offsets()), gyro, accel, dt)
            d = local(Xs[0:1], Xs)
            mean = self.wm @ d
            self.x = retract(Xs[0], mean)
            dev = d - mean
            self.P = (dev.T * self.wc) @ dev + np.diag(self._q_rates * dt)
            used += 1
        return used

    def update_mocap(self, p_meas, q_meas) -> bool:
        used = self._update(np.array(p_meas, float), np.array(q_meas, float))
        if used:
            self.stats.mocap_updates += 1
        else:
            self.stats.mocap_rejected += 1
        return used

    def _update(self, p_meas, q_meas) -> bool:
        if not (np.all(np.isfinite(p_meas)) and np.all(np.isfinite(q_meas))
                and np.linalg.norm(q_meas) > 0.5):
            return False
        q_meas = q_meas / np.linalg.norm(q_meas)
        D = self._sigma_offsets()
        Xs = retract(self.x[None, :], D)
        conj = self.x[6:10] * np.array([1.0, -1.0, -1.0, -1.0])
        Z = np.hstack([Xs[:, 0:3], quat_log(quat_multiply(conj, Xs[:, 6:10]))])
        z_mean = self.wm @ Z
        dz = Z - z_mean
        S = (dz.T * self.wc) @ dz + self.R_mocap
        C = (D.T * self.wc) @ dz
        nu = np.r_[p_meas, quat_log(quat_multiply(conj, q_meas))] - z_mean
        Sinv_nu = np.linalg.solve(S, nu)
        if not float(nu @ Sinv_nu) <= self.GATE:
            return False
        K = np.linalg.solve(S, C.T).T
        self.x = retract(self.x, K @ nu)
        self.P = self.P - K @ S @ K.T
        self.P = 0.5 * (self.P + self.P.T)
        return True


def estimate(block, context) -> np.ndarray:
    """``estimated_state`` of a :class:`apc_drake.sensing.estimator.UkfEstimator` in
    NumPy: the last update's mean propagated with the held IMU sample (:func:`imu_step`)
    to the context's time, through the tool offset
    (:func:`apc_drake.hexarotor.tool.tool_state`)."""
    s = block.GetMyContextFromRoot(context).get_discrete_state(0).get_value()
    x = np.array(s[0:NX], float)
    gyro, accel = np.array(s[243:246], float), np.array(s[246:249], float)
    dt = context.get_time() - s[241]
    if dt > 0.0:
        x = imu_step(x[None, :], gyro, accel, float(dt))[0]
    return tool_state(x[0:3], x[3:6], x[6:10], gyro - x[10:13], block.o_BE)

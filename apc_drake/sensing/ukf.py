"""Error-state Unscented Kalman Filter on the manifold of the body pose.

Nominal state (16): ``p_WB`` (3), ``v_WB`` (3), ``q_WB`` (4, w first), gyro bias ``b_g``
(3, rad/s), accelerometer bias ``b_a`` (3, m/s^2).  The covariance lives on the 15-d
error state ``[dp, dv, dtheta, db_g, db_a]`` with the attitude error a rotation vector
on the right (body side): ``q = q_hat ⊗ exp(dtheta)``.  Sigma points are drawn in
the error space and retracted onto the manifold, so no sigma point is an invalid
quaternion and the attitude mean is taken in the tangent space (plain Euclidean sigma
points on a quaternion would be wrong).

Propagation is driven by IMU samples (gyro and specific force in B); updates use motion
capture position and attitude.  The filter's algebra is compiled
(:mod:`apc_drake.sensing.ukf_kernels`); :class:`Ukf` holds its weights and noise from
the configuration and drives the kernels sample by sample.  Drake systems use it
through :class:`apc_drake.sensing.estimator.UkfEstimator`.  :func:`retract` and
:func:`local` are the manifold operations in NumPy, for the metrics that measure an
estimate's error (the tests hold a NumPy reference filter that checks the kernels).
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np

from apc_drake.config import ImuConfig, MocapConfig, UkfConfig
from apc_drake.hexarotor.rotation import quat_exp, quat_log, quat_multiply
from apc_drake.sensing import ukf_kernels

NX = 16
NE = 15


class E:
    """Slices of the 15-d error state."""

    p = slice(0, 3)
    v = slice(3, 6)
    th = slice(6, 9)
    bg = slice(9, 12)
    ba = slice(12, 15)


def retract(x: np.ndarray, d: np.ndarray) -> np.ndarray:
    """x ⊞ d for nominal states (...,16) and errors (...,15)."""
    x = np.asarray(x, float)
    d = np.asarray(d, float)
    out = np.array(np.broadcast_to(x, d.shape[:-1] + (NX,)), copy=True)
    out[..., 0:6] += d[..., 0:6]
    q = quat_multiply(x[..., 6:10], quat_exp(d[..., E.th]))
    out[..., 6:10] = q / np.linalg.norm(q, axis=-1, keepdims=True)
    out[..., 10:16] += d[..., 9:15]
    return out


def local(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """y ⊟ x (the error d with x ⊞ d = y)."""
    d = np.empty(np.broadcast_shapes(x.shape, y.shape)[:-1] + (NE,))
    d[..., 0:6] = y[..., 0:6] - x[..., 0:6]
    conj = x[..., 6:10] * np.array([1.0, -1.0, -1.0, -1.0])
    d[..., E.th] = quat_log(quat_multiply(conj, y[..., 6:10]))
    d[..., 9:15] = y[..., 10:16] - x[..., 10:16]
    return d


@dc.dataclass
class UkfStats:
    imu_samples: int = 0
    imu_rejected: int = 0
    mocap_updates: int = 0
    mocap_rejected: int = 0


class Ukf:
    """The filter.  ``x`` (16) and ``P`` (15x15) are public; :meth:`predict` and
    :meth:`update_mocap` change them in place and return whether the data was used."""

    GATE = 40.0
    """Mocap innovations with a Mahalanobis distance^2 above this (chi^2, 6 dof, far in
    the tail) are rejected as outliers."""

    def __init__(self, ukf: UkfConfig, imu: ImuConfig, mocap: MocapConfig, x0: np.ndarray,
                 P0: np.ndarray | None = None):
        self.cfg, self.imu, self.mocap = ukf, imu, mocap
        self.x = np.array(x0, float)
        if P0 is None:
            P0 = np.diag(np.r_[np.full(3, ukf.initial_position_std ** 2),
                               np.full(3, ukf.initial_velocity_std ** 2),
                               np.full(3, np.deg2rad(ukf.initial_attitude_std) ** 2),
                               np.full(3, imu.gyro_bias_initial ** 2),
                               np.full(3, imu.accel_bias_initial ** 2)])
        self.P = np.array(P0, float)
        self.P0 = self.P.copy()
        self.P_reset = self.P0.copy()
        """The covariance after a re-initialization of the pose (see
        ``UkfConfig.max_consecutive_rejections``): ``P0`` with the velocity standard
        deviation raised to ``reset_velocity_std``."""
        v = np.diag(self.P_reset)[E.v]
        self.P_reset[E.v, E.v] = np.diag(np.maximum(v, ukf.reset_velocity_std ** 2))
        n = NE
        lam = ukf.alpha ** 2 * (n + ukf.kappa) - n
        self._scale = np.sqrt(n + lam)
        self.wm = np.full(2 * n + 1, 0.5 / (n + lam))
        self.wc = self.wm.copy()
        self.wm[0] = lam / (n + lam)
        self.wc[0] = self.wm[0] + (1 - ukf.alpha ** 2 + ukf.beta)
        s = ukf.process_noise_scale
        self._q_rates = np.r_[np.zeros(3), np.full(3, (s * imu.accel_noise_density) ** 2),
                              np.full(3, (s * imu.gyro_noise_density) ** 2),
                              np.full(3, (s * imu.gyro_bias_random_walk) ** 2),
                              np.full(3, (s * imu.accel_bias_random_walk) ** 2)]
        self.q_outage = np.r_[np.zeros(3), np.full(3, ukf.imu_outage_accel_density ** 2),
                              np.full(3, ukf.imu_outage_gyro_density ** 2), np.zeros(6)]
        """Added to the process noise rates while the IMU sample is stale."""
        self.R_mocap = np.diag(np.r_[np.full(3, mocap.position_noise ** 2),
                                     np.full(3, np.deg2rad(mocap.attitude_noise) ** 2)])
        self.stats = UkfStats()

    def predict(self, samples) -> int:
        """Propagate through IMU samples ``[(dt, gyro (3), accel (3)), ...]`` in order, one
        unscented transform per sample (:func:`ukf_kernels.ukf_predict`).  Non-finite
        samples are skipped (counted in ``stats.imu_rejected``); returns the number
        used."""
        used = 0
        for dt, gyro, accel in samples:
            gyro = np.array(gyro, float)      # fresh C-ordered copies for the kernels
            accel = np.array(accel, float)
            if not (np.isfinite(dt) and dt > 0 and np.all(np.isfinite(gyro))
                    and np.all(np.isfinite(accel))):
                self.stats.imu_rejected += 1
                continue
            self.x, self.P = ukf_kernels.ukf_predict(np.array(self.x, float),
                                                     np.array(self.P, float), gyro, accel,
                                                     float(dt), self.wm, self.wc,
                                                     float(self._scale), self._q_rates)
            used += 1
        return used

    def update_mocap(self, p_meas: np.ndarray, q_meas: np.ndarray) -> bool:
        """Fuse one motion-capture sample (p_WB, q_WB) (:func:`ukf_kernels.ukf_update`).
        Rejects non-finite or outlying samples (counted) and returns whether the sample
        was used."""
        self.x, self.P, code = ukf_kernels.ukf_update(
            np.array(self.x, float), np.array(self.P, float), np.array(p_meas, float),
            np.array(q_meas, float), self.wm, self.wc, float(self._scale), self.R_mocap,
            float(self.GATE))
        used = code == 1
        if used:
            self.stats.mocap_updates += 1
        else:
            self.stats.mocap_rejected += 1
        return used

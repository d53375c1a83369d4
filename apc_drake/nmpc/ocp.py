"""The optimal control problem of eq. 6-8: discrete model, residuals, bounds.

Two variants share this code:

* ``impedance=True`` (PAC): the state is augmented with the impedance state
  ``chi = [delta, delta_dot]`` (eq. 5), integrated by the same RK4 step, and the
  residual compares the robot with the *modified* reference ``r + [delta, delta_dot,
  delta_ddot]`` predicted over the horizon.
* ``impedance=False`` (tracking, the baseline's inner loop): the robot state only; the
  reference it receives already contains the admittance filter's offsets.

Shooting: ``N`` intervals of ``h = horizon / N``, one fixed-step RK4 step each, input
held over the interval.  The quaternion is renormalized after every RK4 step (its
Jacobian includes the normalization), so node quaternions have unit norm.
Everything is vectorized over the nodes.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from apc_drake.config import ImpedanceConfig, NmpcConfig, RobotConfig
from apc_drake.hexarotor import kernels
from apc_drake.hexarotor.allocation import RobotModel
from apc_drake.hexarotor.model import (CHI, NU, X, ModelParams, impedance_matrices,
                                       robot_accelerations, rk4_step)
from apc_drake.hexarotor.rotation import attitude_error, attitude_error_jacobian


class REF:
    """Index slices of one reference node r_k (19 numbers)."""

    p = slice(0, 3)
    v = slice(3, 6)
    a = slice(6, 9)
    q = slice(9, 13)
    w = slice(13, 16)
    w_dot = slice(16, 19)
    size = 19


RESIDUAL_SIZE = 18
"""Rows of the eq. 8 residual: position, velocity, acceleration, attitude, angular
velocity, angular acceleration errors (3 each)."""


def hover_reference(p_WE, num_nodes: int, q_WB=(1.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    """A constant reference (num_nodes, 19): hold ``p_WE`` at attitude ``q_WB``, at rest."""
    ref = np.zeros((num_nodes, REF.size))
    ref[:, REF.p] = p_WE
    ref[:, REF.q] = q_WB
    return ref


class OcpModel:
    """Discrete dynamics, residuals and bounds of the NMPC of eq. 6-8.

    Attributes ``nx`` (22 or 28), ``N``, ``h``, and the 18 diagonal weights ``weights``.
    """

    def __init__(self, robot: RobotConfig, nmpc: NmpcConfig,
                 impedance: ImpedanceConfig | None = None, use_impedance: bool = False):
        self.robot = RobotModel.from_config(robot)
        self.nmpc = nmpc
        self.use_impedance = bool(use_impedance)
        self.P = ModelParams.from_config(self.robot, impedance)
        self.N = int(nmpc.num_intervals)
        self.h = float(nmpc.interval)
        self.nx = X.size + (CHI.size if self.use_impedance else 0)
        self.nu = NU
        self.chi = slice(X.size, X.size + CHI.size)  # only meaningful with impedance
        w = nmpc
        self.weights = np.repeat([w.weight_position, w.weight_velocity, w.weight_acceleration,
                                  w.weight_attitude, w.weight_angular_velocity,
                                  w.weight_angular_acceleration], 3).astype(float)
        self.active_rows = np.flatnonzero(self.weights > 0.0)
        self._need_acc = w.weight_acceleration > 0.0
        self._need_wdot = w.weight_angular_acceleration > 0.0
        # Impedance ODE (eq. 5) chi_dot = A chi + B f: one RK4 step of the linear ODE is
        # exactly chi+ = Phi chi + Gamma f.
        A, B = impedance_matrices(self.P)
        self.A_chi, self.B_chi = A, B
        self._A_dd = np.ascontiguousarray(A[3:6])   # delta_ddot = A_dd chi + B_dd f
        self._B_dd = np.ascontiguousarray(B[3:6])
        hA = self.h * A
        I6 = np.eye(6)
        self.Phi = I6 + hA + hA @ hA / 2 + hA @ hA @ hA / 6 + hA @ hA @ hA @ hA / 24
        self.Gamma = self.h * (I6 + hA / 2 + hA @ hA / 6 + hA @ hA @ hA / 24) @ B

    # ------------------------------------------------------------------ dynamics
    def _rk4_robot(self, Xs, Us, jacobian: bool):
        return rk4_step(Xs, Us, self.h, self.P, jacobian=jacobian)

    def step(self, Xs: np.ndarray, Us: np.ndarray) -> np.ndarray:
        """One shooting interval for each row: (n,nx),(n,6) -> (n,nx)."""
        Xn = np.empty_like(Xs)
        Xn[:, :X.size] = self._rk4_robot(Xs[:, :X.size], Us, jacobian=False)
        if self.use_impedance:
            Xn[:, self.chi] = Xs[:, self.chi] @ self.Phi.T + Xs[:, X.f] @ self.Gamma.T
        return Xn

    def jacobian_buffers(self):
        """Arrays for :meth:`step_and_jacobians` ``out=``: (Xn (N,nx), A (N,nx,nx),
        B (N,nx,6)) with the constant impedance blocks (eq. 5) filled in once."""
        N, nx = self.N, self.nx
        A = np.zeros((N, nx, nx))
        B = np.zeros((N, nx, NU))
        if self.use_impedance:
            A[:, self.chi, self.chi] = self.Phi
            A[:, self.chi, X.f] = self.Gamma
        return np.empty((N, nx)), A, B

    def step_and_jacobians(self, Xs: np.ndarray, Us: np.ndarray, out=None):
        """Step and its exact Jacobians: returns (Xn (n,nx), A (n,nx,nx), B (n,nx,6)).
        With ``out`` (from :meth:`jacobian_buffers`, n = N) the results are written into
        those arrays, which are returned (and overwritten by the next call)."""
        n = Xs.shape[0]
        Xn, A, B = out if out is not None else self.jacobian_buffers()
        if n != A.shape[0]:
            raise ValueError(f"step_and_jacobians: {n} nodes but buffers for {A.shape[0]}")
        P = self.P
        Xr = np.empty((n, X.size)) if self.use_impedance else Xn
        kernels.rk4_steps(np.ascontiguousarray(Xs[:, :X.size]), np.ascontiguousarray(Us),
                          self.h, P.mass, P.J, P.J_inv, P.G_f, P.G_tau, P.o_BE, True, Xr, A, B)
        if self.use_impedance:
            Xn[:, :X.size] = Xr
            Xn[:, self.chi] = Xs[:, self.chi] @ self.Phi.T + Xs[:, X.f] @ self.Gamma.T
        return Xn, A, B

    # ------------------------------------------------------------------ residuals
    def residuals(self, Xs: np.ndarray, refs: np.ndarray, jacobian: bool = False):
        """Eq. 8 residual at each node: (n,nx),(n,19) -> (n,18) [and (n,18,nx)].

        Computed by the compiled :func:`apc_drake.hexarotor.kernels.residuals`;
        :meth:`residuals_reference` is the NumPy version the tests compare it with.
        """
        Xs = np.ascontiguousarray(Xs, dtype=float)
        refs = np.ascontiguousarray(refs, dtype=float)
        n = Xs.shape[0]
        r = np.empty((n, RESIDUAL_SIZE))
        C = np.empty((n, RESIDUAL_SIZE, self.nx) if jacobian else (1, 1, 1))
        P = self.P
        kernels.residuals(Xs, refs, P.mass, P.J, P.J_inv, P.G_f, P.G_tau, P.o_BE,
                          self._need_acc or self._need_wdot, self.use_impedance,
                          self._A_dd, self._B_dd, jacobian, r, C)
        return (r, C) if jacobian else r

    def residuals_reference(self, Xs: np.ndarray, refs: np.ndarray, jacobian: bool = False):
        """NumPy implementation of :meth:`residuals` (same result, slower)."""
        n = Xs.shape[0]
        r = np.zeros((n, RESIDUAL_SIZE))
        need_acc = self._need_acc or self._need_wdot
        if need_acc:
            acc = robot_accelerations(Xs[:, :X.size], self.P, jacobian=jacobian)
            a, w_dot = acc[0], acc[1]
        else:
            a = w_dot = np.zeros((n, 3))
        r[:, 0:3] = Xs[:, X.p] - refs[:, REF.p]
        r[:, 3:6] = Xs[:, X.v] - refs[:, REF.v]
        r[:, 6:9] = a - refs[:, REF.a]
        r[:, 9:12] = attitude_error(Xs[:, X.q], refs[:, REF.q])
        r[:, 12:15] = Xs[:, X.w] - refs[:, REF.w]
        r[:, 15:18] = w_dot - refs[:, REF.w_dot]
        if self.use_impedance:
            chi = Xs[:, self.chi]
            delta, delta_dot = chi[:, CHI.delta], chi[:, CHI.delta_dot]
            delta_ddot = chi @ self.A_chi[3:6].T + Xs[:, X.f] @ self.B_chi[3:6].T  # eq. 5
            r[:, 0:3] -= delta
            r[:, 3:6] -= delta_dot
            r[:, 6:9] -= delta_ddot
        if not jacobian:
            return r
        C = np.zeros((n, RESIDUAL_SIZE, self.nx))
        I3 = np.eye(3)
        C[:, 0:3, X.p] = I3
        C[:, 3:6, X.v] = I3
        if need_acc:
            C[:, 6:9, :X.size] = acc[2]
            C[:, 15:18, :X.size] = acc[3]
        C[:, 9:12, X.q] = attitude_error_jacobian(Xs[:, X.q], refs[:, REF.q])
        C[:, 12:15, X.w] = I3
        if self.use_impedance:
            chi0 = self.chi.start
            C[:, 0:3, chi0:chi0 + 3] = -I3
            C[:, 3:6, chi0 + 3:chi0 + 6] = -I3
            C[:, 6:9, self.chi] -= self.A_chi[3:6]
            C[:, 6:9, X.f] -= self.B_chi[3:6]
        return r, C

    def cost(self, Xs: np.ndarray, refs: np.ndarray, Us: np.ndarray | None = None) -> float:
        """Eq. 7, sum over all nodes of ||residual||^2_Q, plus the input cost
        ``nmpc.input_weight * sum_k ||u_k||^2`` when the inputs ``Us`` are given."""
        r = self.residuals(Xs, refs)
        cost = float(np.sum(self.weights * r * r))
        if Us is not None:
            cost += float(self.nmpc.input_weight * np.sum(np.square(Us)))
        return cost

    # ------------------------------------------------------------------ bounds
    def thrust_bounds(self) -> tuple[float, float]:
        return self.robot.thrust_min, self.robot.thrust_max

    def rate_bounds(self, gammas: np.ndarray):
        """Thrust-rate bounds (eq. 6g) at the node thrusts (n,6) -> two (n,6) arrays."""
        return self.robot.thrust_rate_bounds(gammas)

    def impedance_transition(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact (Phi, Gamma) of eq. 5 over ``dt`` (held force): chi(t+dt) = Phi chi + Gamma f."""
        M = np.zeros((9, 9))
        M[:6, :6] = self.A_chi
        M[:6, 6:] = self.B_chi
        E = scipy.linalg.expm(M * dt)
        return E[:6, :6], E[:6, 6:]

"""The NMPC prediction model of METHOD.md (paper eq. 2-5), in plain numpy.

Robot state ``x = [p, v, q, w, gamma, f]`` (22 numbers, see :data:`X`):
``p = p_WE`` end-effector position in W, ``v = v_WE`` its velocity in W, ``q`` the body
attitude quaternion R_WB (Hamilton, w first), ``w = w_WB_B`` body angular velocity in B,
``gamma`` the six rotor thrusts (N), ``f = f_E_W`` the contact force *on* the end
effector, in W.  Input ``u = d gamma / dt`` (N/s).

Impedance state ``chi = [delta, delta_dot]`` (6 numbers, see :data:`CHI`), eq. 5.

Two implementations of the same equations live here on purpose:

* :func:`robot_dynamics_generic` works on one state with any numpy dtype, including
  Drake's ``AutoDiffXd`` object arrays; it is the reference the tests differentiate.
* :func:`robot_dynamics`, :func:`robot_dynamics_and_jacobian`, :func:`rk4_step` are
  batched over many states with hand-derived exact Jacobians, compiled with numba in
  :mod:`apc_drake.hexarotor.kernels`; the NMPC uses these.

The rotation matrix is the homogeneous quadratic form
``R(q) = (s^2 - r.r) I + 2 r r^T + 2 s [r]x`` (exact rotation for unit q), as in
:func:`apc_drake.hexarotor.rotation.quat_to_rotation`.
"""

from __future__ import annotations

import dataclasses as dc
import math

import numpy as np

from apc_drake.config import GRAVITY, ImpedanceConfig, RobotConfig
from apc_drake.hexarotor import kernels
from apc_drake.hexarotor.allocation import RobotModel


class X:
    """Index slices of the robot state ``x`` (22)."""

    p = slice(0, 3)
    v = slice(3, 6)
    q = slice(6, 10)
    w = slice(10, 13)
    gamma = slice(13, 19)
    f = slice(19, 22)
    size = 22


class CHI:
    """Index slices of the impedance state ``chi`` (6)."""

    delta = slice(0, 3)
    delta_dot = slice(3, 6)
    size = 6


NU = 6
"""Input size (thrust rates)."""


def impedance_diagonals(impedance: ImpedanceConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The diagonals (M, D, K) of eq. 5, each of length 3: as given, or from the eq. 11
    design ``k = mbar w_n^2``, ``d = 2 zeta sqrt(k mbar)`` when ``mass`` is empty."""
    if impedance.mass:
        return (np.array(impedance.mass, float), np.array(impedance.damping, float),
                np.array(impedance.stiffness, float))
    mbar, wn, zeta = (impedance.apparent_mass, impedance.natural_frequency,
                      impedance.damping_ratio)
    k = mbar * wn ** 2                              # eq. 11
    d = 2.0 * zeta * math.sqrt(k * mbar)
    return np.full(3, float(mbar)), np.full(3, d), np.full(3, k)


@dc.dataclass(frozen=True)
class ModelParams:
    """Constant parameters of the prediction model, derived once from the config."""

    mass: float
    J: np.ndarray       # (3,3) inertia about the body origin, B
    J_inv: np.ndarray
    G_f: np.ndarray     # (3,6)
    G_tau: np.ndarray   # (3,6)
    o_BE: np.ndarray    # (3,)
    M: np.ndarray       # (3,) impedance mass diagonal
    D: np.ndarray
    K: np.ndarray

    @staticmethod
    def from_config(robot: RobotConfig | RobotModel,
                    impedance: ImpedanceConfig | None = None) -> "ModelParams":
        model = robot if isinstance(robot, RobotModel) else RobotModel.from_config(robot)
        M, D, K = impedance_diagonals(impedance or ImpedanceConfig())
        return ModelParams(mass=model.mass, J=model.J, J_inv=model.J_inv, G_f=model.G_f,
                           G_tau=model.G_tau, o_BE=model.o_BE, M=M, D=D, K=K)


# ---------------------------------------------------------------------------------------
# Generic single-state implementation (any dtype, e.g. AutoDiffXd)


def _cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def _rot_generic(q):
    s, r1, r2, r3 = q
    rr = r1 * r1 + r2 * r2 + r3 * r3
    d = s * s - rr
    return np.array([
        [d + 2 * r1 * r1, 2 * r1 * r2 - 2 * s * r3, 2 * r1 * r3 + 2 * s * r2],
        [2 * r2 * r1 + 2 * s * r3, d + 2 * r2 * r2, 2 * r2 * r3 - 2 * s * r1],
        [2 * r3 * r1 - 2 * s * r2, 2 * r3 * r2 + 2 * s * r1, d + 2 * r3 * r3]])


def robot_accelerations_generic(x, P: ModelParams):
    """(end-effector acceleration in W, body angular acceleration in B) at state x; eq. 2a, 2b."""
    q, w, gamma, f = x[X.q], x[X.w], x[X.gamma], x[X.f]
    R = _rot_generic(q)
    o = P.o_BE
    # eq. 2b: J wdot = -w x J w + G_tau gamma + o x R^T f
    tau = -_cross(w, P.J @ w) + P.G_tau @ gamma + _cross(o, R.T @ f)
    w_dot = P.J_inv @ tau
    # eq. 2a: pddot = -g z + R G_f gamma / m + f / m + R (wdot x o + w x (w x o))
    a_B = P.G_f @ gamma / P.mass + _cross(w_dot, o) + _cross(w, _cross(w, o))
    a = R @ a_B + f / P.mass + np.array([0.0, 0.0, -GRAVITY])
    return a, w_dot


def robot_dynamics_generic(x, u, P: ModelParams):
    """xdot = f(x, u) for one state (eq. 2-4), dtype-generic."""
    s, r = x[6], x[7:10]
    w = x[X.w]
    a, w_dot = robot_accelerations_generic(x, P)
    # eq. 2c: qdot = 1/2 q ⊗ [0, w]
    q_dot = 0.5 * np.concatenate([[-(r[0] * w[0] + r[1] * w[1] + r[2] * w[2])],
                                  s * w + _cross(r, w)])
    return np.concatenate([x[X.v], a, q_dot, w_dot, u, 0.0 * x[X.f]])  # eq. 3, eq. 4


def impedance_matrices(impedance) -> tuple[np.ndarray, np.ndarray]:
    """(A_chi (6x6), B_chi (6x3)) of eq. 5, ``chi_dot = A_chi chi + B_chi f``, from an
    :class:`ImpedanceConfig` or a :class:`ModelParams`."""
    if isinstance(impedance, ImpedanceConfig):
        M, D, K = impedance_diagonals(impedance)
    else:
        M, D, K = impedance.M, impedance.D, impedance.K
    A = np.zeros((6, 6))
    A[0:3, 3:6] = np.eye(3)
    A[3:6, 0:3] = np.diag(-K / M)
    A[3:6, 3:6] = np.diag(-D / M)
    B = np.zeros((6, 3))
    B[3:6, :] = np.diag(1.0 / M)
    return A, B


# ---------------------------------------------------------------------------------------
# Batched implementation with exact Jacobians (compiled kernels)


def _params(P: ModelParams):
    return P.mass, P.J, P.J_inv, P.G_f, P.G_tau, P.o_BE


def robot_accelerations(Xs: np.ndarray, P: ModelParams, jacobian: bool = False):
    """Batched eq. 2a/2b.  Returns (a (n,3), w_dot (n,3)) and, with ``jacobian``,
    also (da/dx (n,3,22), dw_dot/dx (n,3,22))."""
    Xs = np.ascontiguousarray(Xs[:, :X.size], dtype=float)
    n = Xs.shape[0]
    a, wd = np.empty((n, 3)), np.empty((n, 3))
    shape = (n, 3, X.size) if jacobian else (1, 3, X.size)
    da, dwd = np.empty(shape), np.empty(shape)
    kernels.accelerations_batch(Xs, *_params(P), jacobian, a, wd, da, dwd)
    return (a, wd, da, dwd) if jacobian else (a, wd)


def robot_dynamics(Xs: np.ndarray, Us: np.ndarray, P: ModelParams) -> np.ndarray:
    """Batched xdot = f(x, u): (n,22),(n,6) -> (n,22)."""
    return robot_dynamics_and_jacobian(Xs, Us, P, jacobian=False)


def robot_dynamics_and_jacobian(Xs: np.ndarray, Us: np.ndarray, P: ModelParams,
                                jacobian: bool = True):
    """Batched f(x, u) and df/dx (n,22,22).  df/du is the constant :func:`input_matrix`."""
    Xs = np.ascontiguousarray(Xs, dtype=float)
    Us = np.ascontiguousarray(Us, dtype=float)
    n = Xs.shape[0]
    xdot = np.empty((n, X.size))
    A = np.empty((n, X.size, X.size))
    Ak = np.empty((X.size, X.size))
    da, dwd = np.empty((3, X.size)), np.empty((3, X.size))
    for k in range(n):
        xdot[k] = kernels.dynamics(Xs[k], Us[k], *_params(P), jacobian, Ak, da, dwd)
        A[k] = Ak
    return (xdot, A) if jacobian else xdot


def rk4_step(Xs: np.ndarray, Us: np.ndarray, h: float, P: ModelParams, jacobian: bool = False):
    """One RK4 step of length h per row (input held), quaternion renormalized after it.

    Returns Xn (n,22) and, with ``jacobian``, also dXn/dx (n,22,22) and dXn/du (n,22,6).
    """
    Xs = np.ascontiguousarray(Xs, dtype=float)
    Us = np.ascontiguousarray(Us, dtype=float)
    n = Xs.shape[0]
    Xn = np.empty((n, X.size))
    if jacobian:
        Ax, Bu = np.empty((n, X.size, X.size)), np.empty((n, X.size, NU))
    else:
        Ax, Bu = np.empty((1, X.size, X.size)), np.empty((1, X.size, NU))
    kernels.rk4_steps(Xs, Us, float(h), *_params(P), jacobian, Xn, Ax, Bu)
    return (Xn, Ax, Bu) if jacobian else Xn


def rk4_step_generic(x, u, h: float, P: ModelParams):
    """Reference RK4 step (with renormalization) for one state, dtype-generic."""
    k1 = robot_dynamics_generic(x, u, P)
    k2 = robot_dynamics_generic(x + 0.5 * h * k1, u, P)
    k3 = robot_dynamics_generic(x + 0.5 * h * k2, u, P)
    k4 = robot_dynamics_generic(x + h * k3, u, P)
    xn = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    q = xn[X.q]
    norm = np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return np.concatenate([xn[:6], q / norm, xn[10:]])


def input_matrix() -> np.ndarray:
    """df/du (22x6): the input only drives the thrusts (eq. 3)."""
    B = np.zeros((X.size, NU))
    B[X.gamma, :] = np.eye(NU)
    return B

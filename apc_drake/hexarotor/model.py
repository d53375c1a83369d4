"""The state layout and the constant parameters of the NMPC prediction model (paper eq. 2-5).

Robot state ``x = [p, v, q, w, gamma, f]`` (22 numbers, see :data:`X`):
``p = p_WE`` end-effector position in W, ``v = v_WE`` its velocity in W, ``q`` the body
attitude quaternion R_WB (Hamilton, w first), ``w = w_WB_B`` body angular velocity in B,
``gamma`` the six rotor thrusts (N), ``f = f_E_W`` the contact force *on* the end
effector, in W.  Input ``u = d gamma / dt`` (N/s).

Impedance state ``chi = [delta, delta_dot]`` (6 numbers, see :data:`CHI`), eq. 5.

The equations themselves (eq. 2-4) are written once, in
:mod:`apc_drake.nmpc.models.hexarotor`, and everything the NMPC needs from them
(dynamics, RK4 sensitivities, residual Jacobians) is generated from there.  The impedance
matrices of eq. 5 are here because the admittance filter (a Drake ``LinearSystem``) uses
them too.
"""

from __future__ import annotations

import dataclasses as dc
import math

import numpy as np

from apc_drake.config import ImpedanceConfig, RobotConfig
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


def impedance_matrices(impedance) -> tuple[np.ndarray, np.ndarray]:
    """(A_chi (6x6), B_chi (6x3)) of eq. 5, ``chi_dot = A_chi chi + B_chi f``, from an
    :class:`ImpedanceConfig` or a :class:`ModelParams`."""
    if isinstance(impedance, ImpedanceConfig):
        M, D, K = impedance_diagonals(impedance)
    else:
        M, D, K = impedance.M, impedance.D, impedance.K
    return mass_spring_damper(M, D, K)


def mass_spring_damper(M, D, K):
    """(A (6x6), B (6x3)) of ``y_ddot = M^-1 (u - D y_dot - K y)``, state [y, y_dot],
    for diagonals ``M``, ``D``, ``K`` (eq. 5, and the rotational impedance alike)."""
    M, D, K = (np.asarray(v, float) for v in (M, D, K))
    A = np.zeros((6, 6))
    A[0:3, 3:6] = np.eye(3)
    A[3:6, 0:3] = np.diag(-K / M)
    A[3:6, 3:6] = np.diag(-D / M)
    B = np.zeros((6, 3))
    B[3:6, :] = np.diag(1.0 / M)
    return A, B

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
* :func:`robot_dynamics` / :func:`robot_dynamics_and_jacobian` are batched over many
  states with hand-derived exact Jacobians; the NMPC uses these.

The rotation matrix is the homogeneous quadratic form
``R(q) = (s^2 - r.r) I + 2 r r^T + 2 s [r]x`` (exact rotation for unit q).
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np

from apc_drake.config import GRAVITY, ImpedanceConfig, RobotConfig
from apc_drake.hexarotor.allocation import allocation_matrices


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
    def from_config(robot: RobotConfig, impedance: ImpedanceConfig | None = None) -> "ModelParams":
        G_f, G_tau = allocation_matrices(robot)
        J = np.diag(np.asarray(robot.inertia, float))
        M, D, K = (impedance or ImpedanceConfig()).matrices()
        return ModelParams(mass=float(robot.mass), J=J, J_inv=np.linalg.inv(J), G_f=G_f,
                           G_tau=G_tau, o_BE=np.asarray(robot.tool_offset, float), M=M, D=D, K=K)


# ---------------------------------------------------------------------------------------
# Quaternion helpers (single and batched)


def quat_multiply(a, b):
    """Hamilton product a ⊗ b of w-first quaternions (works on (...,4) arrays)."""
    a = np.asarray(a)
    b = np.asarray(b)
    sa, ra = a[..., 0], a[..., 1:]
    sb, rb = b[..., 0], b[..., 1:]
    s = sa * sb - np.sum(ra * rb, axis=-1)
    r = sa[..., None] * rb + sb[..., None] * ra + np.cross(ra, rb)
    return np.concatenate([s[..., None], r], axis=-1)


def quat_conjugate(q):
    q = np.asarray(q)
    return np.concatenate([q[..., :1], -q[..., 1:]], axis=-1)


def quat_to_rotation(q):
    """R(q) as the homogeneous quadratic form; (...,4) -> (...,3,3)."""
    q = np.asarray(q)
    s, r = q[..., 0], q[..., 1:]
    rr = np.sum(r * r, axis=-1)
    out = (2.0 * r[..., :, None] * r[..., None, :]
           + 2.0 * s[..., None, None] * skew(r))
    out = out + (s * s - rr)[..., None, None] * np.eye(3)
    return out


def skew(v):
    """[v]x for (...,3) arrays."""
    v = np.asarray(v)
    z = np.zeros_like(v[..., 0])
    return np.stack([
        np.stack([z, -v[..., 2], v[..., 1]], axis=-1),
        np.stack([v[..., 2], z, -v[..., 0]], axis=-1),
        np.stack([-v[..., 1], v[..., 0], z], axis=-1)], axis=-2)


def attitude_error(q, q_ref):
    """q ⊖ q_ref: the 3-vector 2 sign(s_e) vec(q_ref* ⊗ q) (about twice the half-angle sine).

    Equals the rotation vector of R_ref^T R to first order.  (...,4),(...,4) -> (...,3).
    """
    e = quat_multiply(quat_conjugate(q_ref), q)
    sign = np.where(np.asarray(e[..., 0], dtype=float) < 0.0, -1.0, 1.0)
    return 2.0 * sign[..., None] * e[..., 1:]


def attitude_error_jacobian(q, q_ref):
    """d(q ⊖ q_ref)/dq, (...,3,4): the error is linear in q for a fixed sign."""
    e = quat_multiply(quat_conjugate(q_ref), q)
    sign = np.where(e[..., 0] < 0.0, -1.0, 1.0)
    # q_ref* ⊗ q = L(q_ref*) q with L the left-multiplication matrix
    c = quat_conjugate(q_ref)
    s, r = c[..., 0], c[..., 1:]
    L = np.empty(c.shape[:-1] + (4, 4))
    L[..., 0, 0] = s
    L[..., 0, 1:] = -r
    L[..., 1:, 0] = r
    L[..., 1:, 1:] = s[..., None, None] * np.eye(3) + skew(r)
    return 2.0 * sign[..., None, None] * L[..., 1:, :]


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


def impedance_matrices(P: ModelParams) -> tuple[np.ndarray, np.ndarray]:
    """(A_chi (6x6), B_chi (6x3)) of eq. 5: chi_dot = A_chi chi + B_chi f."""
    A = np.zeros((6, 6))
    A[0:3, 3:6] = np.eye(3)
    A[3:6, 0:3] = np.diag(-P.K / P.M)
    A[3:6, 3:6] = np.diag(-P.D / P.M)
    B = np.zeros((6, 3))
    B[3:6, :] = np.diag(1.0 / P.M)
    return A, B


# ---------------------------------------------------------------------------------------
# Batched implementation with exact Jacobians


def _d_rot_times(q, v):
    """d(R(q) v)/dq, batched: (n,4),(n,3) -> (n,3,4)."""
    s, r = q[:, 0], q[:, 1:]
    out = np.empty((q.shape[0], 3, 4))
    out[:, :, 0] = 2.0 * s[:, None] * v + 2.0 * np.cross(r, v)
    rv = np.sum(r * v, axis=1)
    out[:, :, 1:] = (-2.0 * v[:, :, None] * r[:, None, :] + 2.0 * rv[:, None, None] * np.eye(3)
                     + 2.0 * r[:, :, None] * v[:, None, :] - 2.0 * s[:, None, None] * skew(v))
    return out


def _d_rot_transpose_times(q, v):
    """d(R(q)^T v)/dq, batched: (n,4),(n,3) -> (n,3,4)."""
    s, r = q[:, 0], q[:, 1:]
    out = np.empty((q.shape[0], 3, 4))
    out[:, :, 0] = 2.0 * s[:, None] * v - 2.0 * np.cross(r, v)
    rv = np.sum(r * v, axis=1)
    out[:, :, 1:] = (-2.0 * v[:, :, None] * r[:, None, :] + 2.0 * rv[:, None, None] * np.eye(3)
                     + 2.0 * r[:, :, None] * v[:, None, :] + 2.0 * s[:, None, None] * skew(v))
    return out


def _mv(A, v):
    """Batched matrix-vector product (n,a,b),(n,b) -> (n,a)."""
    return np.einsum("nij,nj->ni", A, v)


def robot_accelerations(Xs: np.ndarray, P: ModelParams, jacobian: bool = False):
    """Batched eq. 2a/2b.  Returns (a (n,3), w_dot (n,3)) and, with ``jacobian``,
    also (da/dx (n,3,22), dw_dot/dx (n,3,22))."""
    q, w, gamma, f = Xs[:, X.q], Xs[:, X.w], Xs[:, X.gamma], Xs[:, X.f]
    o = P.o_BE
    R = quat_to_rotation(q)
    RT_f = np.einsum("nji,nj->ni", R, f)
    Jw = w @ P.J.T
    tau = -np.cross(w, Jw) + gamma @ P.G_tau.T + np.cross(o, RT_f)
    w_dot = tau @ P.J_inv.T
    wo = np.cross(w, o)
    a_B = gamma @ P.G_f.T / P.mass + np.cross(w_dot, o) + np.cross(w, wo)
    a = _mv(R, a_B) + f / P.mass
    a[:, 2] -= GRAVITY
    if not jacobian:
        return a, w_dot
    n = Xs.shape[0]
    So = skew(o)
    dwd = np.zeros((n, 3, X.size))
    dwd[:, :, X.q] = np.einsum("ij,njk->nik", P.J_inv @ So, _d_rot_transpose_times(q, f))
    dwd[:, :, X.w] = np.einsum("ij,njk->nik", P.J_inv, -skew(w) @ P.J + skew(Jw))
    dwd[:, :, X.gamma] = P.J_inv @ P.G_tau
    dwd[:, :, X.f] = np.einsum("ij,nkj->nik", P.J_inv @ So, R)  # J^-1 [o]x R^T
    # a_B = G_f gamma/m - [o]x w_dot + w x (w x o)
    daB = -np.einsum("ij,njk->nik", So, dwd)
    wdoto = np.sum(w * o, axis=1)
    daB[:, :, X.w] += (wdoto[:, None, None] * np.eye(3) + w[:, :, None] * o[None, None, :]
                       - 2.0 * o[None, :, None] * w[:, None, :])
    daB[:, :, X.gamma] += P.G_f / P.mass
    da = np.einsum("nij,njk->nik", R, daB)
    da[:, :, X.q] += _d_rot_times(q, a_B)
    da[:, :, X.f] += np.eye(3) / P.mass
    return a, w_dot, da, dwd


def robot_dynamics(Xs: np.ndarray, Us: np.ndarray, P: ModelParams) -> np.ndarray:
    """Batched xdot = f(x, u): (n,22),(n,6) -> (n,22)."""
    return robot_dynamics_and_jacobian(Xs, Us, P, jacobian=False)


def robot_dynamics_and_jacobian(Xs: np.ndarray, Us: np.ndarray, P: ModelParams,
                                jacobian: bool = True):
    """Batched f(x, u) and df/dx (n,22,22).  df/du is the constant :func:`input_matrix`."""
    n = Xs.shape[0]
    q, w = Xs[:, X.q], Xs[:, X.w]
    s, r = q[:, 0], q[:, 1:]
    out = robot_accelerations(Xs, P, jacobian=jacobian)
    a, w_dot = out[0], out[1]
    xdot = np.zeros((n, X.size))
    xdot[:, X.p] = Xs[:, X.v]
    xdot[:, X.v] = a
    xdot[:, 6] = -0.5 * np.sum(r * w, axis=1)          # eq. 2c
    xdot[:, 7:10] = 0.5 * (s[:, None] * w + np.cross(r, w))
    xdot[:, X.w] = w_dot
    xdot[:, X.gamma] = Us                              # eq. 3; eq. 4: f_dot = 0
    if not jacobian:
        return xdot
    A = np.zeros((n, X.size, X.size))
    A[:, X.p, X.v] = np.eye(3)
    A[:, X.v, :] = out[2]
    A[:, X.w, :] = out[3]
    A[:, 6, 7:10] = -0.5 * w
    A[:, 6, 10:13] = -0.5 * r
    A[:, 7:10, 6] = 0.5 * w
    A[:, 7:10, 7:10] = -0.5 * skew(w)
    A[:, 7:10, 10:13] = 0.5 * (s[:, None, None] * np.eye(3) + skew(r))
    return xdot, A


def input_matrix() -> np.ndarray:
    """df/du (22x6): the input only drives the thrusts (eq. 3)."""
    B = np.zeros((X.size, NU))
    B[X.gamma, :] = np.eye(NU)
    return B

"""SO(3) helpers shared by the whole package: quaternions (Hamilton, w first), rotation
matrices, the exponential map, the attitude error of eq. 8.

Every function works on a single value or on a batch (leading dimensions), in NumPy,
except the ``*_one`` helpers: the same formulas for one value in scalar arithmetic, for
the blocks that run every few milliseconds (a batched NumPy call costs ten times more on
one quaternion).
The prediction models (:mod:`apc_drake.nmpc.models`) write R(q) and the attitude error
once more as equations (their derivatives are generated from them), and the tests check
that both agree.

Conventions: ``q_WB`` rotates vectors from B to W (``v_W = R(q_WB) v_B``); rotation vectors
``phi`` act on the right, ``q = q_hat ⊗ exp(phi)`` (body-side errors).
"""

from __future__ import annotations

import math

import numpy as np


def quat_multiply(a, b):
    """Hamilton product ``a ⊗ b`` of w-first quaternions, (...,4) x (...,4) -> (...,4)."""
    a = np.asarray(a)
    b = np.asarray(b)
    a0, a1, a2, a3 = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    b0, b1, b2, b3 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack([a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
                     a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
                     a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
                     a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0], axis=-1)


def quat_conjugate(q):
    """``q*`` (the inverse rotation for a unit quaternion)."""
    q = np.asarray(q)
    return np.concatenate([q[..., :1], -q[..., 1:]], axis=-1)


def skew(v):
    """``[v]x`` with ``[v]x u = v x u``; (...,3) -> (...,3,3)."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    out[..., 0, 1] = -z
    out[..., 0, 2] = y
    out[..., 1, 0] = z
    out[..., 1, 2] = -x
    out[..., 2, 0] = -y
    out[..., 2, 1] = x
    return out


def quat_to_rotation(q):
    """``R(q)`` as the homogeneous quadratic form ``(s^2 - r.r) I + 2 r r' + 2 s [r]x``
    (an exact rotation for unit ``q``); (...,4) -> (...,3,3)."""
    q = np.asarray(q, dtype=float)
    s, r = q[..., 0], q[..., 1:]
    rr = np.sum(r * r, axis=-1)
    out = 2.0 * r[..., :, None] * r[..., None, :] + 2.0 * s[..., None, None] * skew(r)
    return out + (s * s - rr)[..., None, None] * np.eye(3)


def quat_exp(phi):
    """Exponential map: rotation vectors (...,3) -> unit quaternions (...,4)."""
    phi = np.asarray(phi, float)
    angle = np.linalg.norm(phi, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half) / angle, with its limit 1/2 at zero
    k = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5)
    return np.concatenate([np.cos(half), k * phi], axis=-1)


def quat_log(q):
    """Logarithm: unit quaternions (...,4) -> rotation vectors (...,3), shortest rotation."""
    q = np.asarray(q, float)
    q = np.where(q[..., :1] < 0.0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    k = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)
    return k * v


def quat_from_yaw(yaw: float) -> np.ndarray:
    """The level attitude with heading ``yaw`` (rad) about z_W."""
    return np.array([np.cos(yaw / 2.0), 0.0, 0.0, np.sin(yaw / 2.0)])


def attitude_error(q, q_ref):
    """``q ⊖ q_ref`` of eq. 8: ``2 sign(s_e) vec(q_ref* ⊗ q)``, twice the sine of the half
    angle along the axis; the rotation vector of ``R_ref' R`` to first order.
    (...,4), (...,4) -> (...,3)."""
    e = quat_multiply(quat_conjugate(q_ref), q)
    sign = np.where(np.asarray(e[..., 0], dtype=float) < 0.0, -1.0, 1.0)
    return 2.0 * sign[..., None] * e[..., 1:]


def rotation_matrix_one(q) -> np.ndarray:
    """``R(q)`` of one unit quaternion, in the form of :func:`quat_to_rotation`."""
    s, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    d = s * s - (x * x + y * y + z * z)
    return np.array([[d + 2 * x * x, 2 * (x * y - s * z), 2 * (x * z + s * y)],
                     [2 * (y * x + s * z), d + 2 * y * y, 2 * (y * z - s * x)],
                     [2 * (z * x - s * y), 2 * (z * y + s * x), d + 2 * z * z]])


def quat_multiply_exp_one(q, phi) -> np.ndarray:
    """``q ⊗ exp(phi)`` for one quaternion and one rotation vector (as
    ``quat_multiply(q, quat_exp(phi))``)."""
    p0, p1, p2 = float(phi[0]), float(phi[1]), float(phi[2])
    angle = math.sqrt(p0 * p0 + p1 * p1 + p2 * p2)
    half = 0.5 * angle
    k = math.sin(half) / angle if angle > 1e-12 else 0.5
    b0, b1, b2, b3 = math.cos(half), k * p0, k * p1, k * p2
    a0, a1, a2, a3 = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    return np.array([a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
                     a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
                     a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
                     a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0])

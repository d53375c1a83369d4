"""The fully actuated hexarotor with its tool, as equations (paper eq. 2-4), written once.

Everything the NMPC needs from this robot is derived from these lines by
:mod:`apc_drake.nmpc.codegen` (SymPy, common subexpressions, numba): the dynamics, its
Jacobians, the RK4 sensitivities.  The prediction models :mod:`.pac` and
:mod:`.tracking` build on :func:`robot`.

State ``x = [p, v, q, w, gamma, f]`` (22, :class:`apc_drake.hexarotor.model.X`): the
end-effector position ``p_WE`` and velocity in W, the body attitude ``q`` (Hamilton, w
first), the body angular velocity ``w_WB_B``, the six rotor thrusts, the contact force on
the end effector in W.  Input ``u = d gamma / dt``.  Parameters: the mass, the inertia
J and its inverse (row-major), G_f and G_tau (3x6, row-major), the tool offset o_BE.
"""

from __future__ import annotations

import numpy as np
import sympy as sp

from apc_drake.config import GRAVITY

PARAMETERS = (("mass", 1), ("J", 9), ("J_inv", 9), ("G_f", 18), ("G_tau", 18), ("o_BE", 3))
"""The robot's parameter vector: (name, size), in order."""


def parameter_vector(P) -> np.ndarray:
    """The numeric parameter vector of :data:`PARAMETERS` from a
    :class:`apc_drake.hexarotor.model.ModelParams`."""
    return np.concatenate([np.ravel(np.asarray(getattr(P, name), float))
                           for name, _ in PARAMETERS])


def _symbols(prefix: str, n: int):
    return sp.Matrix(sp.symbols(f"{prefix}_0:{n}", real=True))


def rotation(q) -> sp.Matrix:
    """R_WB(q), the homogeneous quadratic form (exact rotation for unit q)."""
    s, r = q[0], sp.Matrix(q[1:4])
    return (s * s - r.dot(r)) * sp.eye(3) + 2 * r * r.T + 2 * s * skew(r)


def skew(v) -> sp.Matrix:
    return sp.Matrix([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def robot(torque: bool = False):
    """Symbols and equations of the robot: a dict with ``x`` (22), ``u`` (6), ``p``
    (the parameters), ``xdot`` (eq. 2-4) and the accelerations ``a`` (pddot, W) and
    ``w_dot`` (B) the residuals use.

    With ``torque`` the state has 25 entries: the contact torque on the tool tip about E,
    in E, ``tau`` (x[22:25]), held over the horizon like f (eq. 4), acts on the body in
    eq. 2b (a pure couple; E is aligned with B)."""
    x, u = _symbols("x", 25 if torque else 22), _symbols("u", 6)
    p = _symbols("p", sum(n for _, n in PARAMETERS))
    mass = p[0]
    J = sp.Matrix(3, 3, p[1:10])
    J_inv = sp.Matrix(3, 3, p[10:19])
    G_f = sp.Matrix(3, 6, p[19:37])
    G_tau = sp.Matrix(3, 6, p[37:55])
    o = sp.Matrix(p[55:58])
    v, q, w, gamma, f = x[3:6, 0], x[6:10, 0], x[10:13, 0], x[13:19, 0], x[19:22, 0]
    R = rotation(q)
    # eq. 2b: J wdot = -w x J w + G_tau gamma + [o]x R^T f
    moment = -w.cross(J * w) + G_tau * gamma + o.cross(R.T * f)
    if torque:
        moment += x[22:25, 0]
    w_dot = J_inv * moment
    # eq. 2a: pddot = -g z_W + R G_f gamma / m + f / m + R (wdot x o + w x (w x o))
    a = (R * (G_f * gamma / mass + w_dot.cross(o) + w.cross(w.cross(o))) + f / mass
         + sp.Matrix([0, 0, -GRAVITY]))
    # eq. 2c: qdot = 1/2 q ⊗ [0, w]
    s, r = q[0], q[1:4, 0]
    q_dot = sp.Matrix([-r.dot(w) / 2]).col_join((s * w + r.cross(w)) / 2)
    xdot = sp.Matrix.vstack(v, a, q_dot, w_dot, u, sp.zeros(3 if not torque else 6, 1))  # eq. 3, 4
    return dict(x=x, u=u, p=p, xdot=xdot, a=a, w_dot=w_dot)


def attitude_error(q, q_r) -> sp.Matrix:
    """``q ⊖ q_r``: twice the vector part of q_r^* ⊗ q (eq. 8), the smooth branch
    (the residual generator picks the sign of the scalar part, see
    :func:`apc_drake.hexarotor.rotation.attitude_error`)."""
    s, r = q[0], sp.Matrix(q[1:4])
    sr, rr = q_r[0], -sp.Matrix(q_r[1:4])
    return 2 * (sr * r + s * rr + rr.cross(r))


def attitude_error_scalar(q, q_r):
    """The scalar part of q_r^* ⊗ q, whose sign selects the short way round."""
    s, r = q[0], sp.Matrix(q[1:4])
    return q_r[0] * s + sp.Matrix(q_r[1:4]).dot(r)


def residual(rb: dict, ref, delta, delta_dot, delta_ddot) -> sp.Matrix:
    """Eq. 8, 18 rows: [p - p_r - delta; v - v_r - delta_dot; pddot - a_r - delta_ddot;
    q ⊖ q_r; w - w_r; w_dot - w_dot_r] for the robot ``rb`` (:func:`robot`) and a
    reference node ``ref`` (19: p_r, v_r, a_r, q_r, w_r, w_dot_r)."""
    x = rb["x"]
    q, q_r = x[6:10, 0], ref[9:13, 0]
    # the short way round: the sign of the scalar part of q_r^* ⊗ q
    sign = sp.Piecewise((-1, attitude_error_scalar(q, q_r) < 0), (1, True))
    return sp.Matrix.vstack(x[0:3, 0] - ref[0:3, 0] - delta,
                            x[3:6, 0] - ref[3:6, 0] - delta_dot,
                            rb["a"] - ref[6:9, 0] - delta_ddot,
                            sign * attitude_error(q, q_r),
                            x[10:13, 0] - ref[13:16, 0],
                            rb["w_dot"] - ref[16:19, 0])

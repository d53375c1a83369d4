"""The rotational impedance about the tool frame E, in both controllers' prediction models.

Two definitions on the NMPC layer, both on the robot with the held tool torque
(:func:`apc_drake.nmpc.models.hexarotor.robot` with ``torque=True``: ``tau`` = x[22:25],
the environment's torque on the tool tip about E, in E, held over the horizon like the
force, acting on the body in eq. 2b):

* :func:`pac_definition`: PAC with a 6-D impedance.  State (37): the robot's 25, then
  ``chi = [delta, delta_dot, theta, theta_dot]`` (12): the translational impedance state of
  eq. 5 (driven by f, in W) and the rotational one, ``Jbar theta_ddot = tau - D theta_dot
  - K theta`` (driven by tau, in E; ``theta`` is a rotation vector in E).  The residual is
  eq. 8 against the reference modified by both: ``p_r + delta``, ``v_r + delta_dot``,
  ``a_r + delta_ddot``, the attitude ``q_r ⊗ exp(theta / 2)``, the angular velocity
  ``w_r + theta_dot`` and acceleration ``w_dot_r + theta_ddot``.
* :func:`tracking_definition`: the baseline's tracking NMPC with the held torque (25
  states); its reference already holds the admittance filter's offsets.

The attitude offset is exact: ``exp(theta / 2) = [cos(|theta|/2), sin(|theta|/2) theta /
|theta|]`` written as its Taylor polynomial in ``|theta|^2`` to degree 4 (smooth at
theta = 0, where the closed form's derivative is 0/0; truncation below 3e-13 for
|theta| <= 0.5 rad).  The rates use the small-angle form ``w_d = w_r + theta_dot``:
the angular velocity of ``q_r ⊗ exp(theta / 2)`` is ``exp(-theta) w_r + J_r(theta)
theta_dot``, with ``J_r(theta) theta_dot = theta_dot - theta x theta_dot / 2 + O(theta^2)``,
so the form is exact when theta and theta_dot are parallel (a torque about one axis) and
w_r = 0 (every reference of :class:`apc_drake.scenarios.sources.ReferenceSource`).

Parameters: the robot's, then K/M, D/M, 1/M (translational, 3 each), then K/Jbar, D/Jbar,
1/Jbar (rotational, 3 each; the tracking model has only the robot's).  Reference of a node
(19): [p_r, v_r, a_r, q_r, w_r, w_dot_r].
"""

from __future__ import annotations

import sympy as sp

from apc_drake.nmpc.codegen import ModelDefinition, compile_model
from apc_drake.nmpc.models import hexarotor

ROBOT_SIZE = 25
"""The robot's state with the held torque: [p, v, q, w, gamma, f, tau]."""
TAU = slice(22, 25)
CHI_SIZE = 12
"""[delta, delta_dot, theta, theta_dot]."""


def quaternion_exp_half(theta) -> sp.Matrix:
    """``exp(theta / 2)`` as a unit quaternion (w first), the Taylor polynomial in
    ``s = |theta|^2`` of ``[cos(|theta|/2), sin(|theta|/2) / |theta| * theta]``."""
    s = sp.Matrix(theta).dot(sp.Matrix(theta))
    c = 1 - s / 8 + s ** 2 / 384 - s ** 3 / 46080 + s ** 4 / 10321920
    k = (sp.Rational(1, 2) - s / 48 + s ** 2 / 3840 - s ** 3 / 645120
         + s ** 4 / 185794560)
    return sp.Matrix([c]).col_join(k * sp.Matrix(theta))


def quaternion_multiply(a, b) -> sp.Matrix:
    """Hamilton product a ⊗ b (w first)."""
    a0, av = a[0], sp.Matrix(a[1:4])
    b0, bv = b[0], sp.Matrix(b[1:4])
    return sp.Matrix([a0 * b0 - av.dot(bv)]).col_join(a0 * bv + b0 * av + av.cross(bv))


def _impedance(state, imp, drive):
    """(position, rate, acceleration) of a diagonal mass-spring-damper ``state`` = [y,
    y_dot] with ``imp`` = [K/M, D/M, 1/M] and input ``drive``."""
    y, y_dot = state[0:3, 0], state[3:6, 0]
    y_ddot = sp.Matrix([-imp[i] * y[i] - imp[3 + i] * y_dot[i] + imp[6 + i] * drive[i]
                        for i in range(3)])
    return y, y_dot, y_ddot


def pac_definition() -> ModelDefinition:
    rb = hexarotor.robot(torque=True)
    chi = sp.Matrix(sp.symbols("chi_0:12", real=True))
    imp = sp.Matrix(sp.symbols("imp_0:9", real=True))     # translational K/M, D/M, 1/M
    rot = sp.Matrix(sp.symbols("rot_0:9", real=True))     # rotational K/J, D/J, 1/J
    x = rb["x"].col_join(chi)
    f, tau = rb["x"][19:22, 0], rb["x"][TAU, 0]
    delta, delta_dot, delta_ddot = _impedance(chi[0:6, 0], imp, f)         # eq. 5
    theta, theta_dot, theta_ddot = _impedance(chi[6:12, 0], rot, tau)
    xdot = rb["xdot"].col_join(delta_dot).col_join(delta_ddot).col_join(
        theta_dot).col_join(theta_ddot)
    ref = sp.Matrix(sp.symbols("ref_0:19", real=True))
    # the reference modified by the rotational impedance: attitude, rate, acceleration
    q_d = quaternion_multiply(ref[9:13, 0], quaternion_exp_half(theta))
    modified = sp.Matrix.vstack(ref[0:9, 0], q_d, ref[13:16, 0] + theta_dot,
                                ref[16:19, 0] + theta_ddot)
    residual = hexarotor.residual(rb, modified, delta, delta_dot, delta_ddot)
    return ModelDefinition("pac_rotational", x, rb["u"], rb["p"].col_join(imp).col_join(rot),
                           ref, xdot, residual, unit_quaternion=6)


def tracking_definition() -> ModelDefinition:
    rb = hexarotor.robot(torque=True)
    ref = sp.Matrix(sp.symbols("ref_0:19", real=True))
    zero = sp.zeros(3, 1)
    residual = hexarotor.residual(rb, ref, zero, zero, zero)
    return ModelDefinition("tracking_rotational", rb["x"], rb["u"], rb["p"], ref, rb["xdot"],
                           residual, unit_quaternion=6)


def _compiled(name, build, rows):
    import sys

    return compile_model(name, build, sources=(hexarotor, sys.modules[__name__]), rows=rows)


def pac_compiled(rows=None):
    """The generated module of :func:`pac_definition` (see
    :func:`apc_drake.nmpc.codegen.compile_model`)."""
    return _compiled("pac_rotational", pac_definition, rows)


def tracking_compiled(rows=None):
    """The generated module of :func:`tracking_definition`."""
    return _compiled("tracking_rotational", tracking_definition, rows)

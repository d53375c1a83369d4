"""PAC's prediction model: the robot (eq. 2-4) with the impedance state chi = [delta,
delta_dot] of eq. 5 in it, and the eq. 8 residual against the reference modified by the
predicted impedance response (``p_r + delta``, ``v_r + delta_dot``, ``a_r + delta_ddot``).

State (28): the robot's 22 (:mod:`.hexarotor`) then chi.  Parameters: the robot's, then
the force model's (:mod:`.force`), then K/M, D/M, 1/M (3 each, the impedance diagonals).
The impedance is driven by the force model's predicted force.  Reference of a node (19):
[p_r, v_r, a_r, q_r, w_r, w_dot_r]."""

from __future__ import annotations

import sympy as sp

from apc_drake.nmpc.codegen import ModelDefinition, compile_model
from apc_drake.nmpc.models import force, hexarotor


def definition(force_model: str = "constant") -> ModelDefinition:
    rb = force.apply(hexarotor.robot(), force_model)
    chi = sp.Matrix(sp.symbols("chi_0:6", real=True))
    imp = sp.Matrix(sp.symbols("imp_0:9", real=True))    # K/M, D/M, 1/M
    x = rb["x"].col_join(chi)
    f = rb["f"]
    delta, delta_dot = chi[0:3, 0], chi[3:6, 0]
    # eq. 5: delta_ddot = M^-1 (-D delta_dot - K delta + f_c)
    delta_ddot = sp.Matrix([-imp[i] * delta[i] - imp[3 + i] * delta_dot[i] + imp[6 + i] * f[i]
                            for i in range(3)])
    xdot = rb["xdot"].col_join(delta_dot).col_join(delta_ddot)
    ref = sp.Matrix(sp.symbols("ref_0:19", real=True))
    residual = hexarotor.residual(rb, ref, delta, delta_dot, delta_ddot)
    return ModelDefinition(f"pac_{force_model}", x, rb["u"], rb["p"].col_join(imp), ref, xdot, residual,
                           unit_quaternion=6)


def compiled(rows=None, force_model: str = "constant"):
    """The generated module of this model with the residual ``rows`` the cost uses (see
    :func:`apc_drake.nmpc.codegen.compile_model`) and the force model ``force_model``."""
    import sys

    return compile_model(f"pac_{force_model}", lambda: definition(force_model),
                         sources=(hexarotor, force, sys.modules[__name__]), rows=rows)

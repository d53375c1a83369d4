"""The tracking NMPC's prediction model (the baseline's inner loop): the robot (eq. 2-4)
and the eq. 8 residual against the reference as given (the admittance filter has
already added its offsets to it).  State (22), parameters and reference as in
:mod:`.hexarotor`."""

from __future__ import annotations

import sympy as sp

from apc_drake.nmpc.codegen import ModelDefinition, compile_model
from apc_drake.nmpc.models import hexarotor


def definition() -> ModelDefinition:
    rb = hexarotor.robot()
    ref = sp.Matrix(sp.symbols("ref_0:19", real=True))
    zero = sp.zeros(3, 1)
    residual = hexarotor.residual(rb, ref, zero, zero, zero)
    return ModelDefinition("tracking", rb["x"], rb["u"], rb["p"], ref, rb["xdot"], residual,
                           unit_quaternion=6)


def compiled(rows=None):
    """The generated module of this model with the residual ``rows`` the cost uses (see
    :func:`apc_drake.nmpc.codegen.compile_model`)."""
    import sys

    return compile_model("tracking", definition, sources=(hexarotor, sys.modules[__name__]),
                         rows=rows)

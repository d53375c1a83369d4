"""The tracking NMPC's prediction model (the baseline's inner loop): the robot (eq. 2-4)
and the eq. 8 residual against the reference as given (the admittance filter has
already added its offsets to it; that filter only ever sees the measured force).  State
(22) and reference as in :mod:`.hexarotor`; parameters the robot's, then the force
model's (:mod:`.force`), which sets the force the prediction carries over the horizon."""

from __future__ import annotations

import sympy as sp

from apc_drake.nmpc.codegen import ModelDefinition, compile_model
from apc_drake.nmpc.models import force, hexarotor


def definition(force_model: str = "constant") -> ModelDefinition:
    rb = force.apply(hexarotor.robot(), force_model)
    ref = sp.Matrix(sp.symbols("ref_0:19", real=True))
    zero = sp.zeros(3, 1)
    residual = hexarotor.residual(rb, ref, zero, zero, zero)
    return ModelDefinition(f"tracking_{force_model}", rb["x"], rb["u"], rb["p"], ref,
                           rb["xdot"], residual, unit_quaternion=6)


def compiled(rows=None, force_model: str = "constant"):
    """The generated module of this model with the residual ``rows`` the cost uses (see
    :func:`apc_drake.nmpc.codegen.compile_model`) and the force model ``force_model``."""
    import sys

    return compile_model(f"tracking_{force_model}", lambda: definition(force_model),
                         sources=(hexarotor, force, sys.modules[__name__]), rows=rows)

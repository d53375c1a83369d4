"""Contact-force models of the prediction (``nmpc.force_model``): how the contact force
on the tool evolves over the horizon, one definition each, applied to the robot's
equations (:func:`apc_drake.nmpc.models.hexarotor.robot`) of every prediction model.

The robot's state keeps its layout: the last three entries ``f`` are the contact force
in W, set to the measured force at every update.  A force model replaces the force in
eq. 2a and 2b (and in PAC's eq. 5) by its *predicted* force and gives ``f`` its
dynamics:

* ``constant`` (the paper's): the measured force held over the horizon, ``f_dot = 0``;
  the predicted force is ``f``.
* ``decaying``: the force relaxes to zero, ``f_dot = -f / tau``
  (``nmpc.force_time_constant``); the predicted force is ``f``, i.e.
  ``f(t) = f_0 exp(-t / tau)``.
* ``environment``: the force is that of a Kelvin-Voigt plane (the
  :class:`apc_drake.sensing.surface.SurfaceEstimator`'s model) at the predicted tool
  state: with normal ``n`` into the surface, a point ``c`` of it, penetration
  ``delta = n.(p - c)``,

      f_env = -n  k eps softplus((delta + (d / k) n.v) / eps)  sigmoid(delta / eps),

  a smooth version of ``-n max(0, k delta + d n.v)`` for ``delta > 0`` and zero
  outside contact.  ``f`` is held (``f_dot = 0``) but enters no equation (it only carries
  the measurement, so that the state layout and the prediction port stay the same for
  every model).  Why smooth: the RTI linearizes the prediction at every node; with the
  exact ``max`` the force has no derivative outside contact (the linearization cannot
  see a surface it has not reached) and jumps at contact, so a predicted trajectory
  that approaches the surface would get no gradient from it.  With the smooth max the
  predicted force, and its derivative, start ``eps`` before the surface, so the
  prediction anticipates the contact across the interval in which it is made.  The
  width ``eps`` is a parameter (set per step, see
  :func:`apc_drake.nmpc.ocp.environment_parameters`): the smooth force departs from the
  exact one by at most ``k eps ln 2``; the parameters are the estimated surface's.

Each model is one entry of :data:`FORCE_MODELS`: its parameters and a function that
rewrites the robot's equations.  The derivatives stay generated
(:mod:`apc_drake.nmpc.codegen`).
"""

from __future__ import annotations

import dataclasses as dc

import sympy as sp

from apc_drake.hexarotor.model import X


def softplus(z):
    """``log(1 + exp(z))`` written so that neither branch overflows (each branch is
    smooth and they agree, so the derivatives are continuous)."""
    return sp.Piecewise((z + sp.log(1 + sp.exp(-z)), z > 0), (sp.log(1 + sp.exp(z)), True))


def sigmoid(z):
    """``1 / (1 + exp(-z))``, overflow-free in both branches (see :func:`softplus`)."""
    return sp.Piecewise((1 / (1 + sp.exp(-z)), z >= 0), (sp.exp(z) / (1 + sp.exp(z)), True))


def environment_force(p, v, params):
    """The smooth Kelvin-Voigt force of the module docstring at tool position ``p`` and
    velocity ``v`` (W); ``params`` = [n (3), point (3), k, d, eps]."""
    n = sp.Matrix(params[0:3])
    c = sp.Matrix(params[3:6])
    k, d, eps = params[6], params[7], params[8]
    delta = n.dot(sp.Matrix(p) - c)
    phi = k * eps * softplus((k * delta + d * n.dot(sp.Matrix(v))) / (k * eps))
    return -n * (phi * sigmoid(delta / eps))


@dc.dataclass(frozen=True)
class ForceModel:
    """One contact-force model: its parameter names (appended after the robot's
    parameters, in this order) and ``apply(f_state, p, v, params) -> (f_pred, f_dot)``,
    the predicted force that enters the equations and the dynamics of the force
    state."""

    name: str
    parameters: tuple
    apply: object


def _constant(f, p, v, params):
    return f, sp.zeros(3, 1)


def _decaying(f, p, v, params):
    inv_tau = params[0]
    return f, -inv_tau * f


def _environment(f, p, v, params):
    return environment_force(p, v, params), sp.zeros(3, 1)


FORCE_MODELS = {
    "constant": ForceModel("constant", (), _constant),
    "decaying": ForceModel("decaying", ("inv_tau",), _decaying),
    "environment": ForceModel("environment", ("n_x", "n_y", "n_z", "c_x", "c_y", "c_z",
                                              "k", "d", "eps"), _environment),
}
"""The force models by name (``nmpc.force_model``)."""


def apply(rb: dict, name: str) -> dict:
    """The robot ``rb`` (:func:`apc_drake.nmpc.models.hexarotor.robot`) with the force
    model ``name``: its parameters appended to ``rb["p"]``, the force in ``xdot``, ``a``
    and ``w_dot`` replaced by the predicted force, ``xdot`` of the force state by the
    model's; ``rb["f"]`` is the predicted force (what eq. 5 is driven by)."""
    model = FORCE_MODELS[name]
    x = rb["x"]
    f_state = x[X.f, 0]
    params = sp.Matrix(sp.symbols(f"force_0:{len(model.parameters)}", real=True)) \
        if model.parameters else sp.zeros(0, 1)
    f_pred, f_dot = model.apply(f_state, x[X.p, 0], x[X.v, 0], params)
    out = dict(rb)
    if name != "constant":
        subs = dict(zip(list(f_state), list(f_pred)))
        out["xdot"] = rb["xdot"].xreplace(subs)
        out["a"] = rb["a"].xreplace(subs)
        out["w_dot"] = rb["w_dot"].xreplace(subs)
        out["xdot"][X.f, 0] = f_dot
    out["p"] = rb["p"].col_join(params)
    out["f"] = sp.Matrix(f_pred)
    return out

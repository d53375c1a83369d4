"""Shared helpers of the prediction-model tests (test_model, test_rotational_model,
test_force_models): random states and references, and the checks of the generated
derivatives against Drake AutoDiffXd (the generic, AutoDiff-capable functions of
:func:`apc_drake.nmpc.codegen.generic_functions` evaluated on
``InitializeAutoDiff`` vectors)."""

import numpy as np
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff

from apc_drake.hexarotor.model import X
from apc_drake.nmpc import codegen
from apc_drake.nmpc.ocp import hover_reference

TOLERANCE = 1e-10
"""Largest relative difference of a generated derivative from AutoDiff's."""


def random_states(rng, n, nx=X.size, adjust=None):
    """``n`` random states of size ``nx`` (unit quaternions, thrusts in [0.5, 12] N,
    forces of a few N) and inputs; ``adjust(Xs)`` changes the states in place before the
    inputs are drawn (so that the draws of the inputs follow those it makes)."""
    Xs = rng.normal(size=(n, nx))
    Xs[:, X.q] /= np.linalg.norm(Xs[:, X.q], axis=1, keepdims=True)
    Xs[:, X.gamma] = rng.uniform(0.5, 12.0, (n, 6))
    Xs[:, X.f] *= 5.0
    if adjust is not None:
        adjust(Xs)
    return Xs, rng.normal(size=(n, 6)) * 10.0


def random_refs(rng, n):
    """``n`` random 19-element references (position to acceleration, unit quaternion,
    angular velocity and acceleration) around a hover."""
    refs = hover_reference([0.4, 0.0, 1.0], n)
    refs[:, 0:9] += rng.normal(size=(n, 9))
    q_ref = rng.normal(size=(n, 4))
    refs[:, 9:13] = q_ref / np.linalg.norm(q_ref, axis=1, keepdims=True)
    refs[:, 13:19] = rng.normal(size=(n, 6))
    return refs


def rel_err(a, b):
    """Largest difference of ``a`` from ``b``, relative to the largest entry of ``b``."""
    return np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-12)


def _err(a, b, whole):
    """:func:`rel_err`, or relative to the largest entry of ``whole`` (the full
    gradient) when given."""
    return rel_err(a, b) if whole is None else \
        np.max(np.abs(a - b)) / max(np.max(np.abs(whole)), 1e-12)


def assert_dynamics_jacobians_match_autodiff(ocp, f, Xs, Us, whole_scale=False):
    """The generated continuous dynamics and its Jacobians (``dynamics_jacobian``) at
    each state equal AutoDiff's through the generic ``f`` (value to 1e-12, derivatives to
    :data:`TOLERANCE` relative to each block, or to the whole gradient with
    ``whole_scale``).  Returns the input Jacobians ``B``, one per state."""
    Bs = []
    for i in range(len(Xs)):
        xdot, A, B = np.empty(ocp.nx), np.zeros((ocp.nx, ocp.nx)), np.zeros((ocp.nx, 6))
        ocp.model.dynamics_jacobian(Xs[i], Us[i], ocp.params, xdot, A, B)
        ad = InitializeAutoDiff(np.r_[Xs[i], Us[i]])[:, 0]
        fa = np.array(f(ad[:ocp.nx], ad[ocp.nx:], ocp.params))
        np.testing.assert_allclose(ExtractValue(fa)[:, 0], xdot, rtol=1e-12, atol=1e-12)
        G = ExtractGradient(fa)
        whole = G if whole_scale else None
        assert _err(A, G[:, :ocp.nx], whole) < TOLERANCE
        assert _err(B, G[:, ocp.nx:], whole) < TOLERANCE
        Bs.append(B)
    return Bs


def assert_rk4_sensitivities_match_autodiff(ocp, f, Xs, Us, whole_scale=False):
    """One RK4 step and its sensitivities (``step_and_jacobians``) equal AutoDiff's
    through :func:`apc_drake.nmpc.codegen.rk4_generic` (value to 1e-12, derivatives to
    :data:`TOLERANCE`, see :func:`assert_dynamics_jacobians_match_autodiff`).  Returns
    ``(Xn, Ax, Bu)``."""
    Xn, Ax, Bu = ocp.step_and_jacobians(Xs, Us)
    for i in range(len(Xs)):
        ad = InitializeAutoDiff(np.r_[Xs[i], Us[i]])[:, 0]
        xn = codegen.rk4_generic(f, ad[:ocp.nx], ad[ocp.nx:], ocp.params, ocp.h, X.q.start)
        np.testing.assert_allclose(ExtractValue(xn)[:, 0], Xn[i], rtol=1e-12, atol=1e-12)
        G = ExtractGradient(xn)
        whole = G if whole_scale else None
        assert _err(Ax[i], G[:, :ocp.nx], whole) < TOLERANCE
        assert _err(Bu[i], G[:, ocp.nx:], whole) < TOLERANCE
    return Xn, Ax, Bu


def assert_residual_jacobians_match_autodiff(ocp, res, Xs, refs):
    """The generated residuals of eq. 8 and their Jacobians (``residuals(...,
    jacobian=True)``) on the active rows equal AutoDiff's through the generic ``res``
    (value to 1e-12, Jacobian to :data:`TOLERANCE`).  Returns ``(r, C)``."""
    r, C = ocp.residuals(Xs, refs, jacobian=True)
    rows = ocp.active_rows
    for i in range(len(Xs)):
        ad = InitializeAutoDiff(Xs[i])[:, 0]
        ra = np.array(res(ad, refs[i], ocp.params))
        np.testing.assert_allclose(r[i, rows], ExtractValue(ra)[rows, 0], rtol=1e-12,
                                   atol=1e-12)
        assert rel_err(C[i, rows], ExtractGradient(ra)[rows]) < TOLERANCE
    return r, C

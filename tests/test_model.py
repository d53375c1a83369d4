"""The prediction models (PAC and tracking): generated derivatives against Drake
AutoDiffXd (1e-10) and finite differences; RK4 accuracy."""

import numpy as np
import pytest
import scipy.linalg
import sympy as sp

from apc_drake.config import ImpedanceConfig, NmpcConfig, RobotConfig
from apc_drake.hexarotor.model import X, impedance_matrices
from apc_drake.hexarotor.rotation import (attitude_error, quat_exp, quat_log, quat_multiply,
                                          quat_to_rotation)
from apc_drake.nmpc import codegen
from apc_drake.nmpc.models import hexarotor, pac, tracking
from apc_drake.nmpc.ocp import OcpModel
from autodiff import (assert_dynamics_jacobians_match_autodiff,
                      assert_residual_jacobians_match_autodiff,
                      assert_rk4_sensitivities_match_autodiff, random_refs,
                      random_states, rel_err)

ROBOT = RobotConfig(tool_offset=[0.4, 0.05, -0.1])
IMPEDANCE = ImpedanceConfig(apparent_mass=1.3, damping_ratio=0.7)
KINDS = {"pac": (True, pac), "tracking": (False, tracking)}


def _ocp(kind, **nmpc):
    return OcpModel(ROBOT, NmpcConfig(**nmpc), IMPEDANCE, use_impedance=KINDS[kind][0])


def _generic(kind):
    return codegen.generic_functions(KINDS[kind][1].definition())


@pytest.mark.parametrize("kind", KINDS)
def test_generated_continuous_jacobians_match_autodiff(rng, kind):
    ocp = _ocp(kind)
    f, _ = _generic(kind)
    Xs, Us = random_states(rng, 8, ocp.nx)
    for B in assert_dynamics_jacobians_match_autodiff(ocp, f, Xs, Us):
        np.testing.assert_array_equal(B[X.gamma], np.eye(6))      # eq. 3


@pytest.mark.parametrize("kind", KINDS)
def test_generated_rk4_sensitivities_match_autodiff(rng, kind):
    ocp = _ocp(kind)
    f, _ = _generic(kind)
    Xs, Us = random_states(rng, ocp.N, ocp.nx)
    assert_rk4_sensitivities_match_autodiff(ocp, f, Xs, Us)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("acc_weights", [0.0, 1.0])
def test_generated_residual_jacobians_match_autodiff(rng, kind, acc_weights):
    ocp = _ocp(kind, weight_acceleration=acc_weights, weight_angular_acceleration=acc_weights)
    _, res = _generic(kind)
    Xs, _ = random_states(rng, 6, ocp.nx)
    refs = random_refs(rng, 6)
    r, C = assert_residual_jacobians_match_autodiff(ocp, res, Xs, refs)
    rows = ocp.active_rows
    assert rows.size == (18 if acc_weights else 12)
    off = np.setdiff1d(np.arange(18), rows)
    assert np.all(r[:, off] == 0.0) and np.all(C[:, off] == 0.0)   # not generated


@pytest.mark.parametrize("kind", KINDS)
def test_rk4_jacobian_matches_central_differences(rng, kind):
    ocp = _ocp(kind)
    Xs, Us = random_states(rng, 1, ocp.nx)
    eps = 1e-6
    _, Ax, Bu = ocp.step_and_jacobians(np.repeat(Xs, ocp.N, 0), np.repeat(Us, ocp.N, 0))
    J = np.zeros((ocp.nx, ocp.nx + 6))
    z = np.r_[Xs[0], Us[0]]
    for j in range(z.size):
        zp, zm = z.copy(), z.copy()
        zp[j] += eps
        zm[j] -= eps
        fp = ocp.step(zp[None, :ocp.nx], zp[None, ocp.nx:])[0]
        fm = ocp.step(zm[None, :ocp.nx], zm[None, ocp.nx:])[0]
        J[:, j] = (fp - fm) / (2 * eps)
    assert rel_err(Ax[0], J[:, :ocp.nx]) < 1e-6
    assert rel_err(Bu[0], J[:, ocp.nx:]) < 1e-6


def test_rk4_keeps_unit_quaternion_and_matches_fine_integration(rng):
    ocp = _ocp("tracking")
    Xs, Us = random_states(rng, 4)
    Xn = ocp.step(Xs, Us)
    np.testing.assert_allclose(np.linalg.norm(Xn[:, X.q], axis=1), 1.0, atol=1e-14)
    # 100 steps of 1 ms reach nearly the same state (RK4 is 4th order)
    Xf = Xs.copy()
    for _ in range(100):
        Xf = ocp.step(Xf, Us, 0.001)
    assert np.max(np.abs(Xf - Xn)) < 1e-3 * max(1.0, np.max(np.abs(Xn)))


def test_pac_impedance_block_is_the_rk4_transition_of_eq5(rng):
    """PAC's chi rows: RK4 of the linear eq. 5 is exactly (Phi, Gamma)."""
    ocp = _ocp("pac")
    Xs, Us = random_states(rng, ocp.N, ocp.nx)
    Xn, Ax, _ = ocp.step_and_jacobians(Xs, Us)
    np.testing.assert_allclose(Xn[:, ocp.chi], Xs[:, ocp.chi] @ ocp.Phi.T
                               + Xs[:, X.f] @ ocp.Gamma.T, atol=1e-13)
    np.testing.assert_allclose(Ax[:, ocp.chi, ocp.chi], np.broadcast_to(ocp.Phi, (ocp.N, 6, 6)),
                               atol=1e-14)
    np.testing.assert_allclose(Ax[:, ocp.chi, X.f], np.broadcast_to(ocp.Gamma, (ocp.N, 6, 3)),
                               atol=1e-14)


@pytest.mark.parametrize("kind", KINDS)
def test_generated_residual_is_eq8(rng, kind):
    """The generated residual against eq. 8 written with the NumPy helpers (the attitude
    error of apc_drake.hexarotor.rotation, the impedance matrices of eq. 5), both
    attitude signs."""
    ocp = _ocp(kind)
    Xs, _ = random_states(rng, 8, ocp.nx)
    refs = random_refs(rng, 8)
    refs[::2, 9:13] = Xs[::2, X.q] * [1, 1, 1, 1] + 0.1       # near q: positive scalar part
    refs[1::2, 9:13] = -Xs[1::2, X.q] + 0.1                   # near -q: negative
    refs[:, 9:13] /= np.linalg.norm(refs[:, 9:13], axis=1, keepdims=True)
    r = ocp.residuals(Xs, refs)
    delta = np.zeros((8, 6)) if kind == "tracking" else Xs[:, ocp.chi]
    np.testing.assert_allclose(r[:, 0:3], Xs[:, X.p] - refs[:, 0:3] - delta[:, 0:3], atol=1e-14)
    np.testing.assert_allclose(r[:, 3:6], Xs[:, X.v] - refs[:, 3:6] - delta[:, 3:6], atol=1e-14)
    np.testing.assert_allclose(r[:, 9:12], attitude_error(Xs[:, X.q], refs[:, 9:13]),
                               atol=1e-14)
    np.testing.assert_allclose(r[:, 12:15], Xs[:, X.w] - refs[:, 13:16], atol=1e-14)
    if kind == "pac":
        ocp_a = _ocp(kind, weight_acceleration=1.0)
        A_chi, B_chi = impedance_matrices(IMPEDANCE)
        dd = Xs[:, ocp.chi] @ A_chi[3:6].T + Xs[:, X.f] @ B_chi[3:6].T
        ra = ocp_a.residuals(Xs, refs)
        f, _ = _generic("tracking")
        p = ocp_a.params[:58]
        a = np.array([f(x[:X.size], np.zeros(6), p)[3:6] for x in Xs])
        np.testing.assert_allclose(ra[:, 6:9], a - refs[:, 6:9] - dd, atol=1e-12)


def test_attitude_error(rng):
    q_ref = rng.normal(size=(5, 4))
    q_ref /= np.linalg.norm(q_ref, axis=1, keepdims=True)
    # a small known rotation about a known axis: the error is close to the rotation vector
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    angle = 0.05
    dq = np.r_[np.cos(angle / 2), np.sin(angle / 2) * axis]
    q = quat_multiply(q_ref, np.tile(dq, (5, 1)))
    e = attitude_error(q, q_ref)
    np.testing.assert_allclose(e, np.tile(axis * 2 * np.sin(angle / 2), (5, 1)), atol=1e-12)
    # sign invariance: -q is the same attitude
    np.testing.assert_allclose(attitude_error(-q, q_ref), e, atol=1e-12)


def test_impedance_rk4_and_exact_transition():
    ocp = OcpModel(RobotConfig(), NmpcConfig(), ImpedanceConfig(), use_impedance=True)
    A, B = impedance_matrices(ocp.P)
    Phi, Gamma = ocp.impedance_transition(0.1)
    M = np.zeros((9, 9))
    M[:6, :6], M[:6, 6:] = A, B
    E = scipy.linalg.expm(M * 0.1)
    np.testing.assert_allclose(Phi, E[:6, :6], atol=1e-14)
    np.testing.assert_allclose(Gamma, E[:6, 6:], atol=1e-14)
    # one RK4 step of the linear ODE is 4th-order accurate against the exact transition
    assert np.max(np.abs(ocp.Phi - Phi)) < 1e-4
    assert np.max(np.abs(ocp.Gamma - Gamma)) < 1e-5


def test_one_rotation_convention_everywhere(rng):
    """The prediction model's R(q) and the NumPy helpers agree, and R(q) matches the
    exponential map: exp(angle * axis) rotates by angle about axis."""
    qs = sp.symbols("q0:4", real=True)
    rot = sp.lambdify([qs], hexarotor.rotation(qs).tolist(), modules="math")
    for _ in range(5):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        np.testing.assert_allclose(np.array(rot(q), float), quat_to_rotation(q), atol=1e-15)
    axis = np.array([0.0, 0.0, 1.0])
    R = quat_to_rotation(quat_exp(0.5 * np.pi * axis))
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)
    phi = rng.normal(size=(4, 3))
    np.testing.assert_allclose(quat_log(quat_exp(phi * 0.3)), phi * 0.3, atol=1e-12)


def test_tool_helper_matches_the_batched_rotation(rng):
    from apc_drake.hexarotor.tool import plant_state_to_tool_state
    for _ in range(5):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        p, w_W, v = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
        o = np.array([0.4, 0.05, -0.1])
        out = plant_state_to_tool_state(np.r_[q, p, w_W, v], o)
        R = quat_to_rotation(q)
        np.testing.assert_allclose(out[0:3], p + R @ o, atol=1e-14)
        np.testing.assert_allclose(out[3:6], v + np.cross(w_W, R @ o), atol=1e-14)
        np.testing.assert_allclose(out[10:13], R.T @ w_W, atol=1e-14)

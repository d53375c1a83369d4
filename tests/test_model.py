"""The prediction model: compiled Jacobians against Drake AutoDiffXd and finite differences."""

import numpy as np
import pytest
import scipy.linalg
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff

from apc_drake.config import ImpedanceConfig, NmpcConfig, RobotConfig
from apc_drake.hexarotor import kernels
from apc_drake.hexarotor.model import (ModelParams, X, impedance_matrices, rk4_step,
                                       rk4_step_generic, robot_dynamics_and_jacobian,
                                       robot_dynamics_generic)
from apc_drake.hexarotor.rotation import (attitude_error, attitude_error_jacobian, quat_exp,
                                          quat_log, quat_multiply, quat_to_rotation)
from apc_drake.nmpc.ocp import OcpModel, hover_reference


def _random_states(rng, n):
    Xs = rng.normal(size=(n, X.size))
    Xs[:, X.q] /= np.linalg.norm(Xs[:, X.q], axis=1, keepdims=True)
    Xs[:, X.gamma] = rng.uniform(0.5, 12.0, (n, 6))
    Xs[:, X.f] *= 5.0
    return Xs, rng.normal(size=(n, 6)) * 10.0


def _rel_err(a, b):
    return np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-12)


@pytest.fixture
def params():
    return ModelParams.from_config(RobotConfig(tool_offset=[0.4, 0.05, -0.1]))


def test_continuous_jacobian_matches_autodiff(rng, params):
    Xs, Us = _random_states(rng, 8)
    f, A = robot_dynamics_and_jacobian(Xs, Us, params)
    for i in range(len(Xs)):
        ad = InitializeAutoDiff(np.r_[Xs[i], Us[i]])[:, 0]
        fa = robot_dynamics_generic(ad[:X.size], ad[X.size:], params)
        np.testing.assert_allclose(ExtractValue(fa)[:, 0], f[i], rtol=1e-12, atol=1e-12)
        G = ExtractGradient(fa)
        assert _rel_err(A[i], G[:, :X.size]) < 1e-10
        np.testing.assert_array_equal(G[:, X.size:][X.gamma], np.eye(6))


def test_rk4_jacobians_match_autodiff(rng, params):
    Xs, Us = _random_states(rng, 6)
    h = 0.1
    Xn, Ax, Bu = rk4_step(Xs, Us, h, params, jacobian=True)
    for i in range(len(Xs)):
        ad = InitializeAutoDiff(np.r_[Xs[i], Us[i]])[:, 0]
        xn = rk4_step_generic(ad[:X.size], ad[X.size:], h, params)
        np.testing.assert_allclose(ExtractValue(xn)[:, 0], Xn[i], rtol=1e-12, atol=1e-12)
        G = ExtractGradient(xn)
        assert _rel_err(Ax[i], G[:, :X.size]) < 1e-9
        assert _rel_err(Bu[i], G[:, X.size:]) < 1e-9


def test_rk4_jacobian_matches_central_differences(rng, params):
    Xs, Us = _random_states(rng, 1)
    h, eps = 0.1, 1e-6
    _, Ax, Bu = rk4_step(Xs, Us, h, params, jacobian=True)
    J = np.zeros((X.size, X.size + 6))
    z = np.r_[Xs[0], Us[0]]
    for j in range(z.size):
        zp, zm = z.copy(), z.copy()
        zp[j] += eps
        zm[j] -= eps
        fp = rk4_step(zp[None, :X.size], zp[None, X.size:], h, params)[0]
        fm = rk4_step(zm[None, :X.size], zm[None, X.size:], h, params)[0]
        J[:, j] = (fp - fm) / (2 * eps)
    assert _rel_err(Ax[0], J[:, :X.size]) < 1e-6
    assert _rel_err(Bu[0], J[:, X.size:]) < 1e-6


def test_rk4_keeps_unit_quaternion_and_matches_fine_integration(rng, params):
    Xs, Us = _random_states(rng, 4)
    Xn = rk4_step(Xs, Us, 0.1, params)
    np.testing.assert_allclose(np.linalg.norm(Xn[:, X.q], axis=1), 1.0, atol=1e-14)
    # 100 steps of 1 ms reach nearly the same state (RK4 is 4th order)
    Xf = Xs.copy()
    for _ in range(100):
        Xf = rk4_step(Xf, Us, 0.001, params)
    assert np.max(np.abs(Xf - Xn)) < 1e-3 * max(1.0, np.max(np.abs(Xn)))


def test_attitude_error_and_its_jacobian(rng):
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
    J = attitude_error_jacobian(q, q_ref)
    eps = 1e-7
    for j in range(4):
        d = np.zeros(4)
        d[j] = eps
        fd = (attitude_error(q + d, q_ref) - attitude_error(q - d, q_ref)) / (2 * eps)
        np.testing.assert_allclose(J[:, :, j], fd, atol=1e-7)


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


def test_residual_jacobian_matches_finite_differences(rng):
    nmpc = NmpcConfig(weight_acceleration=1.0, weight_angular_acceleration=1.0)
    ocp = OcpModel(RobotConfig(), nmpc, ImpedanceConfig(), use_impedance=True)
    Xs = rng.normal(size=(3, ocp.nx))
    Xs[:, X.q] /= np.linalg.norm(Xs[:, X.q], axis=1, keepdims=True)
    refs = hover_reference([0.4, 0.0, 1.0], 3)
    r, C = ocp.residuals(Xs, refs, jacobian=True)
    eps = 1e-6
    for j in range(ocp.nx):
        Xp, Xm = Xs.copy(), Xs.copy()
        Xp[:, j] += eps
        Xm[:, j] -= eps
        fd = (ocp.residuals(Xp, refs) - ocp.residuals(Xm, refs)) / (2 * eps)
        np.testing.assert_allclose(C[:, :, j], fd, atol=1e-6 * max(1.0, np.abs(fd).max()))


@pytest.mark.parametrize("use_impedance", [False, True])
@pytest.mark.parametrize("acc_weights", [0.0, 1.0])
def test_compiled_residuals_match_numpy_reference(rng, use_impedance, acc_weights):
    nmpc = NmpcConfig(weight_acceleration=acc_weights, weight_angular_acceleration=acc_weights)
    ocp = OcpModel(RobotConfig(), nmpc, ImpedanceConfig(), use_impedance=use_impedance)
    Xs = rng.normal(size=(6, ocp.nx))
    Xs[:, X.q] /= np.linalg.norm(Xs[:, X.q], axis=1, keepdims=True)
    refs = hover_reference([0.4, 0.0, 1.0], 6)
    refs[:, 0:9] += rng.normal(size=(6, 9))
    q_ref = rng.normal(size=(6, 4))
    refs[:, 9:13] = q_ref / np.linalg.norm(q_ref, axis=1, keepdims=True)
    refs[:, 13:19] = rng.normal(size=(6, 6))
    r, C = ocp.residuals(Xs, refs, jacobian=True)
    r_ref, C_ref = ocp.residuals_reference(Xs, refs, jacobian=True)
    active = ocp.active_rows
    np.testing.assert_allclose(r[:, active], r_ref[:, active], atol=1e-12)
    np.testing.assert_allclose(C[:, active], C_ref[:, active], atol=1e-12)
    if acc_weights:
        np.testing.assert_allclose(r, r_ref, atol=1e-12)
        np.testing.assert_allclose(C, C_ref, atol=1e-12)


def test_one_rotation_convention_everywhere(rng):
    """The compiled kernels' R(q) and the NumPy helpers agree, and R(q) matches the
    exponential map: exp(angle * axis) rotates by angle about axis."""
    for _ in range(5):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        np.testing.assert_allclose(kernels._rot(q), quat_to_rotation(q), atol=1e-15)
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

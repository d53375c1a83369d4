"""The rotational-impedance prediction models (apc_drake.nmpc.models.rotational): generated
derivatives against Drake AutoDiffXd (1e-10), the residual against eq. 8 with the
reference attitude ``q_r ⊗ exp(theta / 2)`` written with the NumPy rotation helpers, the
held torque in eq. 2b, the rotational impedance block against the exact transition."""

import numpy as np
import pytest
import scipy.linalg

from apc_drake.config import (ImpedanceConfig, NmpcConfig, RobotConfig,
                              RotationalImpedanceConfig)
from apc_drake.hexarotor.allocation import RobotModel
from apc_drake.hexarotor.model import X
from apc_drake.hexarotor.rotation import attitude_error, quat_exp, quat_multiply
from apc_drake.nmpc import codegen
from apc_drake.nmpc.models import rotational
from apc_drake.nmpc.ocp import OcpModel
from autodiff import (assert_residual_jacobians_match_autodiff,
                      assert_rk4_sensitivities_match_autodiff, random_refs)
from autodiff import random_states as _states

ROBOT = RobotConfig(tool_offset=[0.4, 0.05, -0.1])
ROT = RotationalImpedanceConfig(enabled=True, inertia=[0.3, 0.5, 0.8],
                                damping=[1.0, 2.0, 0.4], stiffness=[2.0, 1.0, 3.0])
IMPEDANCE = ImpedanceConfig(apparent_mass=1.3, damping_ratio=0.7, rotational=ROT)
KINDS = {"pac": (True, rotational.pac_definition),
         "tracking": (False, rotational.tracking_definition)}
TAU = rotational.TAU


def _ocp(kind, **nmpc):
    return OcpModel(ROBOT, NmpcConfig(**nmpc), IMPEDANCE, use_impedance=KINDS[kind][0])


def _theta(Xs):
    if Xs.shape[1] > 25:
        Xs[:, 31:34] *= 0.3          # theta: rotation vectors up to about 1 rad


def _random_states(rng, n, nx):
    return _states(rng, n, nx, adjust=_theta)


def test_layout():
    pac, tracking = _ocp("pac"), _ocp("tracking")
    assert (pac.nx, pac.robot_size, pac.chi_size, pac.chi) == (37, 25, 12, slice(25, 37))
    assert tracking.nx == 25
    np.testing.assert_array_equal(pac.held, [19, 20, 21, 22, 23, 24])
    # off: the paper's models, unchanged
    off = OcpModel(ROBOT, NmpcConfig(), ImpedanceConfig(), use_impedance=True)
    assert (off.nx, off.chi, off.rotational) == (28, slice(22, 28), False)


@pytest.mark.parametrize("kind", KINDS)
def test_generated_rk4_sensitivities_match_autodiff(rng, kind):
    ocp = _ocp(kind)
    f, _ = codegen.generic_functions(KINDS[kind][1]())
    Xs, Us = _random_states(rng, ocp.N, ocp.nx)
    assert_rk4_sensitivities_match_autodiff(ocp, f, Xs, Us)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("acc_weights", [0.0, 1.0])
def test_generated_residual_jacobians_match_autodiff(rng, kind, acc_weights):
    ocp = _ocp(kind, weight_acceleration=acc_weights, weight_angular_acceleration=acc_weights)
    _, res = codegen.generic_functions(KINDS[kind][1]())
    Xs, _ = _random_states(rng, 6, ocp.nx)
    refs = random_refs(rng, 6)
    assert_residual_jacobians_match_autodiff(ocp, res, Xs, refs)


def test_residual_is_eq8_against_the_rotated_reference(rng):
    """Attitude row: q ⊖ (q_r ⊗ exp(theta/2)) with the exact exponential of the NumPy
    helpers; rate rows: w - (w_r + theta_dot), w_dot - (w_dot_r + theta_ddot)."""
    ocp = _ocp("pac", weight_angular_acceleration=1.0)
    Xs, _ = _random_states(rng, 8, ocp.nx)
    refs = random_refs(rng, 8)
    theta, theta_dot = Xs[:, 31:34], Xs[:, 34:37]
    q_d = quat_multiply(refs[:, 9:13], quat_exp(theta))
    # near q and near -q: both signs of the scalar part
    Xs[::2, X.q] = quat_multiply(q_d[::2], quat_exp(0.2 * rng.normal(size=(4, 3))))
    Xs[1::2, X.q] = -quat_multiply(q_d[1::2], quat_exp(0.2 * rng.normal(size=(4, 3))))
    r = ocp.residuals(Xs, refs)
    np.testing.assert_allclose(r[:, 9:12], attitude_error(Xs[:, X.q], q_d), atol=1e-12)
    np.testing.assert_allclose(r[:, 12:15], Xs[:, X.w] - refs[:, 13:16] - theta_dot,
                               atol=1e-14)
    J, D, K = ROT.diagonals()
    theta_ddot = (Xs[:, TAU] - D * theta_dot - K * theta) / J
    f, _ = codegen.generic_functions(rotational.tracking_definition())
    w_dot = np.array([f(x[:25], np.zeros(6), ocp.params[:58])[10:13] for x in Xs])
    np.testing.assert_allclose(r[:, 15:18], w_dot - refs[:, 16:19] - theta_ddot, atol=1e-12)
    # the translational rows as in PAC
    np.testing.assert_allclose(r[:, 0:3], Xs[:, X.p] - refs[:, 0:3] - Xs[:, 25:28], atol=1e-14)


def test_quaternion_exp_polynomial_is_the_exponential(rng):
    import sympy as sp

    th = sp.Matrix(sp.symbols("a b c", real=True))
    fn = sp.lambdify([list(th)], list(rotational.quaternion_exp_half(th)))
    for scale in (1e-8, 0.1, 0.5):
        v = scale * rng.normal(size=3) / np.sqrt(3)
        np.testing.assert_allclose(fn(v), quat_exp(v), atol=3e-13)


def test_held_torque_acts_on_the_body_in_eq2b(rng):
    """w_dot of the torque model minus that of the torque-free robot is J^-1 tau."""
    f25, _ = codegen.generic_functions(rotational.tracking_definition())
    from apc_drake.nmpc.models import tracking
    f22, _ = codegen.generic_functions(tracking.definition())
    ocp = _ocp("tracking")
    Xs, Us = _random_states(rng, 4, 25)
    J_inv = RobotModel.from_config(ROBOT).J_inv
    for x, u in zip(Xs, Us):
        d = np.array(f25(x, u, ocp.params)) - np.r_[f22(x[:22], u, ocp.params), 0, 0, 0]
        np.testing.assert_allclose(d[10:13], J_inv @ x[TAU], rtol=1e-12, atol=1e-12)
        # a pure couple: the tool's acceleration changes only through w_dot x o_BE
        assert np.all(d[22:25] == 0.0)


def test_rotational_block_is_the_rk4_transition(rng):
    """The chi rows (translational and rotational) of one RK4 step are (Phi, Gamma) on
    [f, tau], and Phi, Gamma over a period match the exact transition of the two
    mass-spring-dampers to RK4's order."""
    ocp = _ocp("pac")
    Xs, Us = _random_states(rng, ocp.N, ocp.nx)
    Xn, Ax, _ = ocp.step_and_jacobians(Xs, Us)
    np.testing.assert_allclose(Xn[:, ocp.chi], Xs[:, ocp.chi] @ ocp.Phi.T
                               + Xs[:, ocp.held] @ ocp.Gamma.T, atol=1e-13)
    np.testing.assert_allclose(Ax[:, ocp.chi, ocp.chi],
                               np.broadcast_to(ocp.Phi, (ocp.N, 12, 12)), atol=1e-14)
    Phi, Gamma = ocp.impedance_transition(0.004)
    J, D, K = ROT.diagonals()
    for i in range(3):                       # one rotational axis, written out
        A = np.array([[0.0, 1.0], [-K[i] / J[i], -D[i] / J[i]]])
        M = np.zeros((3, 3))
        M[:2, :2], M[1, 2] = A, 1.0 / J[i]
        E = scipy.linalg.expm(M * 0.004)
        idx = [6 + i, 9 + i]
        np.testing.assert_allclose(Phi[np.ix_(idx, idx)], E[:2, :2], atol=1e-14)
        np.testing.assert_allclose(Gamma[idx, 3 + i], E[:2, 2], atol=1e-14)
    assert np.all(Gamma[0:6, 3:6] == 0.0) and np.all(Gamma[6:12, 0:3] == 0.0)

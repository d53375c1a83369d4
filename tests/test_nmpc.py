"""The RTI solver: converged SQP against an independent NLP solve, PAC vs tracking,
predicted impedance against the analytic response, failure fallbacks."""

import copy
import dataclasses as dc

import numpy as np
import pytest
import scipy.linalg
from pydrake.autodiffutils import AutoDiffXd
from pydrake.solvers import IpoptSolver, MathematicalProgram, SnoptSolver, SolverOptions

from apc_drake.config import ImpedanceConfig, NmpcConfig, RobotConfig
from apc_drake.hexarotor.allocation import RobotModel, hover_thrusts
from apc_drake.hexarotor.model import CHI, X, impedance_diagonals, impedance_matrices
from apc_drake.nmpc import codegen
from apc_drake.nmpc.models import tracking
from apc_drake.nmpc.ocp import REF, OcpModel, hover_reference, model_parameters
from apc_drake.nmpc.qp import QpStatus
from apc_drake.nmpc.rti import (STATUS_INVALID_INPUT, STATUS_OK, STATUS_QP_FAILED,
                                NmpcController, RtiSolver, initial_guess)

ROBOT = RobotConfig()
MODEL = RobotModel.from_config(ROBOT)
P_HOVER = np.array([0.4, 0.0, 1.0])


def hover_state(offset=(0.0, 0.0, 0.0), force=(0.0, 0.0, 0.0)):
    x = np.zeros(X.size)
    x[X.p] = P_HOVER + np.asarray(offset)
    x[X.q] = [1.0, 0.0, 0.0, 0.0]
    x[X.gamma] = hover_thrusts(ROBOT)
    x[X.f] = force
    return x


# ----------------------------------------------------------------------------- the NLP
def _residual_generic(x, ref, chi):
    """eq. 8 (position, velocity, attitude, angular velocity rows), written independently."""
    s, r = x[6], x[7:10]
    sr, rr = ref[REF.q][0], -ref[REF.q][1:]           # q_ref conjugate
    # vector part of q_ref* ⊗ q
    vec = sr * r + s * rr + np.array([rr[1] * r[2] - rr[2] * r[1], rr[2] * r[0] - rr[0] * r[2],
                                      rr[0] * r[1] - rr[1] * r[0]])
    w_part = sr * s - (rr[0] * r[0] + rr[1] * r[1] + rr[2] * r[2])
    sign = 1.0 if float(w_part.value() if isinstance(w_part, AutoDiffXd) else w_part) >= 0 else -1.0
    return np.concatenate([x[X.p] - ref[REF.p] - chi[CHI.delta],
                           x[X.v] - ref[REF.v] - chi[CHI.delta_dot],
                           2.0 * sign * vec, x[X.w] - ref[REF.w]])


def solve_full_nlp(ocp: OcpModel, x0, refs, Xguess, Uguess, solver="snopt"):
    """The OCP of eq. 6-8 as one nonlinear program for IPOPT (tests only)."""
    N, nx = ocp.N, ocp.nx
    P = ocp.P
    prog = MathematicalProgram()
    Xv = prog.NewContinuousVariables(N + 1, nx, "x")
    Uv = prog.NewContinuousVariables(N, 6, "u")
    prog.AddBoundingBoxConstraint(x0, x0, Xv[0])
    A_chi, B_chi = impedance_matrices(P)
    h = ocp.h

    def chi_step(chi, f):  # one RK4 step of the linear impedance ODE, written out
        g = lambda c: A_chi @ c + B_chi @ f  # noqa: E731
        k1 = g(chi)
        k2 = g(chi + 0.5 * h * k1)
        k3 = g(chi + 0.5 * h * k2)
        k4 = g(chi + h * k3)
        return chi + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)

    f_robot, _ = codegen.generic_functions(tracking.definition())    # eq. 2-4
    p_robot = model_parameters(P, use_impedance=False)

    def defect(z):
        xk, uk, xn = z[:nx], z[nx:nx + 6], z[nx + 6:]
        out = [codegen.rk4_generic(f_robot, xk[:X.size], uk, p_robot, h, X.q.start)
               - xn[:X.size]]
        if ocp.use_impedance:
            out.append(chi_step(xk[X.size:], xk[X.f]) - xn[X.size:])
        return np.concatenate(out)

    for k in range(N):
        prog.AddConstraint(defect, np.zeros(nx), np.zeros(nx), np.r_[Xv[k], Uv[k], Xv[k + 1]])
        prog.AddBoundingBoxConstraint(MODEL.thrust_min, MODEL.thrust_max, Xv[k + 1][X.gamma])
        lo, hi = ROBOT.thrust_rate_limits
        prog.AddBoundingBoxConstraint(lo, hi, Uv[k])
    w = np.r_[np.full(3, ocp.nmpc.weight_position), np.full(3, ocp.nmpc.weight_velocity),
              np.full(3, ocp.nmpc.weight_attitude), np.full(3, ocp.nmpc.weight_angular_velocity)]
    R_u = ocp.nmpc.input_weight
    for k in range(N):
        prog.AddQuadraticCost(2.0 * R_u * np.eye(6), np.zeros(6), Uv[k], is_convex=True)
    for k in range(N + 1):
        def cost(xk, ref=refs[k]):
            chi = xk[X.size:] if ocp.use_impedance else np.zeros(6)
            r = _residual_generic(xk, ref, chi)
            return np.sum(w * r * r)
        prog.AddCost(cost, Xv[k])
    prog.SetInitialGuess(Xv, Xguess)
    prog.SetInitialGuess(Uv, Uguess)
    options = SolverOptions()
    if solver == "snopt":
        nlp = SnoptSolver()
        options.SetOption(nlp.id(), "Major optimality tolerance", 1e-9)
        options.SetOption(nlp.id(), "Major feasibility tolerance", 1e-10)
        options.SetOption(nlp.id(), "Major iterations limit", 2000)
    else:
        nlp = IpoptSolver()
        options.SetOption(nlp.id(), "tol", 1e-10)
        options.SetOption(nlp.id(), "max_iter", 3000)
    result = nlp.Solve(prog, None, options)
    # SNOPT info 41 = "current point cannot be improved": the requested 1e-9 optimality
    # is beyond its numerical reach here; the comparison below still checks the point.
    ok = result.is_success() or (solver == "snopt" and _details(result) == 41)
    assert ok, (result.get_solution_result(), _details(result))
    return result.GetSolution(Xv), result.GetSolution(Uv), result.get_optimal_cost()


def _details(result):
    d = result.get_solver_details()
    return getattr(d, "info", getattr(d, "status", None))


@pytest.mark.parametrize("use_impedance", [False, True], ids=["tracking", "pac"])
def test_converged_sqp_equals_full_nlp(use_impedance):
    nmpc = NmpcConfig(horizon=0.5, num_intervals=5)
    ocp = OcpModel(ROBOT, nmpc, ImpedanceConfig(), use_impedance=use_impedance)
    solver = RtiSolver(ocp)
    x0 = hover_state(offset=(0.15, -0.1, 0.05), force=(-3.0, 0.0, 0.0))
    x0[X.v] = [0.1, 0.0, -0.1]
    if use_impedance:
        x0 = np.r_[x0, [-0.05, 0.0, 0.0, -0.1, 0.0, 0.0]]
    refs = hover_reference(P_HOVER, ocp.N + 1)
    Xg, Ug = initial_guess(ocp, x0)
    X_nlp, U_nlp, cost_nlp = solve_full_nlp(ocp, x0, refs, Xg, Ug)
    Xs, Us = Xg, Ug
    for _ in range(60):
        res = solver.step(x0, refs, Xs, Us)
        assert res.ok
        step = np.max(np.abs(res.U - Us))
        Xs, Us = res.X, res.U
        if step < 1e-9:
            break
    assert step < 1e-7, "the SQP did not converge"
    # the constraints hold at the SQP solution: dynamics, thrust and rate bounds
    defects = ocp.step(Xs[:-1], Us) - Xs[1:]
    assert np.max(np.abs(defects)) < 1e-8
    assert np.all(Xs[1:, X.gamma] >= MODEL.thrust_min - 1e-6)
    assert np.all(Xs[1:, X.gamma] <= MODEL.thrust_max + 1e-6)
    assert np.all(Us >= -20.0 - 1e-6) and np.all(Us <= 25.0 + 1e-6)
    # some rate bound is active, so the comparison exercises the inequality constraints
    assert np.any(np.isclose(Us, -20.0, atol=1e-4) | np.isclose(Us, 25.0, atol=1e-4))
    assert ocp.cost(Xs, refs, Us) == pytest.approx(cost_nlp, rel=1e-6)
    # The cost is nearly flat along the last thrust rates (Hessian eigenvalues ~1e-5
    # against ~1e6), so two solvers agree on those to ~1e-3 N/s while the applied first
    # input, the states and the cost agree tightly.
    np.testing.assert_allclose(Us[0], U_nlp[0], atol=1e-4)
    np.testing.assert_allclose(Us, U_nlp, atol=5e-3)
    np.testing.assert_allclose(Xs[:, :X.gamma.start], X_nlp[:, :X.gamma.start], atol=1e-5)
    np.testing.assert_allclose(Xs, X_nlp, atol=5e-4)


class Stepper:
    """Drives the pure controller: keeps the memory between calls, as the Drake block
    does with its Context."""

    def __init__(self, ocp, period=1 / 250):
        self.ctl = NmpcController(ocp, period)
        self.m = self.ctl.initial_memory()

    def __call__(self, x, refs):
        u, self.m, _ = self.ctl.control(self.m, x, refs)
        return u, self.m


def test_free_flight_pac_equals_tracking():
    """With f_c = 0 and chi = 0 the impedance stays at zero: PAC is a plain tracker."""
    nmpc = NmpcConfig()
    pac = Stepper(OcpModel(ROBOT, nmpc, ImpedanceConfig(), True))
    trk = Stepper(OcpModel(ROBOT, nmpc, ImpedanceConfig(), False))
    refs = hover_reference(P_HOVER, nmpc.num_intervals + 1)
    x = hover_state(offset=(0.05, -0.03, 0.02))
    for _ in range(10):
        u_pac, m_pac = pac(x, refs)
        u_trk, m_trk = trk(x, refs)
        assert m_pac.status == m_trk.status == STATUS_OK
        np.testing.assert_allclose(u_pac, u_trk, atol=1e-6)
        np.testing.assert_allclose(m_pac.X[:, :X.size], m_trk.X, atol=1e-7)
        np.testing.assert_array_equal(m_pac.X[:, X.size:], 0.0)
        x[X.gamma] += u_pac / 250


def test_pac_predicted_delta_matches_analytic_impedance_response():
    imp = ImpedanceConfig(mass=[2.8] * 3, damping=[5.0] * 3, stiffness=[11.2] * 3)
    nmpc = NmpcConfig()
    ocp = OcpModel(ROBOT, nmpc, imp, True)
    step = Stepper(ocp)
    f = np.array([-4.0, 2.0, 0.0])
    x = hover_state(force=f)
    refs = hover_reference(P_HOVER, nmpc.num_intervals + 1)
    _, m = step(x, refs)
    # chi_0 = 0 at the first step; the prediction at t_k = k h is the step response
    M, D, K = impedance_diagonals(imp)
    times = ocp.h * np.arange(ocp.N + 1)
    for axis in range(3):
        A = np.array([[0.0, 1.0], [-K[axis] / M[axis], -D[axis] / M[axis]]])
        b = np.array([0.0, 1.0 / M[axis]])
        x_ss = -np.linalg.solve(A, b * f[axis])
        analytic = np.array([x_ss - scipy.linalg.expm(A * t) @ x_ss for t in times])
        pred = m.X[:, X.size:][:, [axis, 3 + axis]]
        np.testing.assert_allclose(pred, analytic, atol=2e-5 * max(1.0, abs(f[axis])))
    # eq. 6e: chi_0 of the next step is the previous prediction at t + Ts (exactly)
    chi_prev = m.X[0, X.size:].copy()
    _, m = step(x, refs)
    Phi, Gamma = ocp.impedance_transition(1 / 250)
    np.testing.assert_allclose(m.chi, Phi @ chi_prev + Gamma @ f, atol=1e-14)


def test_qp_failure_falls_back_to_shifted_solution():
    """Thrusts above the maximum that the rate bounds cannot bring back within one
    interval make every QP infeasible: each step fails, falls back to the shifted
    previous solution (a command within the rate bounds) and is counted."""
    ocp = OcpModel(ROBOT, NmpcConfig(max_consecutive_failures=3), ImpedanceConfig(), True)
    step = Stepper(ocp)
    refs = hover_reference(P_HOVER, ocp.N + 1)
    x = hover_state(offset=(0.2, 0.0, 0.0))
    _, m = step(x, refs)
    assert m.status == STATUS_OK
    x[X.gamma] = MODEL.thrust_max + 5.0      # 0.1 s at -20 N/s removes only 2 N
    statuses, qp = [], []
    for _ in range(7):
        u, m = step(x, refs)
        statuses.append(m.status)
        qp.append(m.qp_status)
        assert np.all(np.isfinite(u))
        lo, hi = MODEL.thrust_rate_bounds(x[X.gamma])
        assert np.all(u >= lo) and np.all(u <= hi)
    assert all(s == STATUS_QP_FAILED for s in statuses)
    assert all(q == QpStatus.INFEASIBLE for q in qp)
    assert m.failures == 7
    # the warm start was reset after 3 failures in a row, twice
    assert m.consecutive_failures == 1


def test_non_finite_inputs_fall_back_without_exception():
    ocp = OcpModel(ROBOT, NmpcConfig(), ImpedanceConfig(), True)
    step = Stepper(ocp)
    refs = hover_reference(P_HOVER, ocp.N + 1)
    x = hover_state(offset=(0.05, 0.0, 0.0))
    _, m = step(x, refs)
    assert m.status == STATUS_OK
    bad = x.copy()
    bad[X.f][0] = np.nan
    u_bad, m = step(bad, refs)
    assert m.status == STATUS_INVALID_INPUT and np.all(np.isfinite(u_bad))
    bad_refs = refs.copy()
    bad_refs[3, 0] = np.inf
    u_bad, m = step(x, bad_refs)
    assert m.status == STATUS_INVALID_INPUT and np.all(np.isfinite(u_bad))
    assert np.all(np.isfinite(m.chi))
    _, m = step(x, refs)
    assert m.status == STATUS_OK and m.failures == 2


def test_control_is_a_pure_function_of_memory_and_inputs():
    """Same memory and inputs give bit-identical outputs, and the memory passed in is
    not changed (so a Drake Context can be copied, reset and rerun)."""
    ocp = OcpModel(ROBOT, NmpcConfig(), ImpedanceConfig(), True)
    ctl = NmpcController(ocp, 1 / 250)
    refs = hover_reference(P_HOVER, ocp.N + 1)
    x = hover_state(offset=(0.1, 0.0, 0.0), force=(-2.0, 0.0, 0.0))
    m = ctl.initial_memory()
    for _ in range(3):
        _, m, _ = ctl.control(m, x, refs)
    X_before, U_before = np.array(m.X), np.array(m.U)
    u1, m1, _ = ctl.control(m, x, refs)
    u2, m2, _ = NmpcController(ocp, 1 / 250).control(m, x, refs)
    np.testing.assert_array_equal(u1, u2)
    np.testing.assert_array_equal(m1.X, m2.X)
    np.testing.assert_array_equal(m.X, X_before)
    np.testing.assert_array_equal(m.U, U_before)
    assert m1.steps == m.steps + 1
    with pytest.raises(dc.FrozenInstanceError):
        m.steps = 0
    with pytest.raises(ValueError):
        m.X[0, 0] = 1.0                     # the arrays are read-only too
    assert copy.deepcopy(m) is m            # so Drake's Context copies can share it


def test_thrust_dependent_rate_bounds_hold_at_every_node():
    """With rotor acceleration limits the rate bounds depend on the node thrusts (eq. 6g)."""
    robot = RobotConfig(rotor_acceleration_limits=[-30.0, 30.0])
    model = RobotModel.from_config(robot)
    ocp = OcpModel(robot, NmpcConfig(), ImpedanceConfig(), True)
    step = Stepper(ocp)
    refs = hover_reference(P_HOVER, ocp.N + 1)
    x = hover_state(offset=(0.3, -0.2, 0.1))
    x[X.gamma] = hover_thrusts(robot)
    for _ in range(20):
        u, m = step(x, refs)
        assert m.status == STATUS_OK
        # the applied command respects the bounds at the current thrust exactly
        lo0, hi0 = model.thrust_rate_bounds(x[X.gamma])
        assert np.all(u >= lo0 - 1e-9) and np.all(u <= hi0 + 1e-9)
        x[X.gamma] += u / 250
    # RTI linearizes the bounds at the warm start; iterated at one state, the SQP
    # converges and then they hold at every node of its own trajectory
    x0 = np.r_[x, m.chi]
    Xs, Us = m.X.copy(), m.U.copy()
    Xs[0] = x0
    for _ in range(40):
        res = step.ctl.solver.step(x0, refs, Xs, Us)
        assert res.ok
        Xs, Us = res.X, res.U
    lo, hi = model.thrust_rate_bounds(Xs[:-1, X.gamma])
    assert np.all(Us >= lo - 1e-6) and np.all(Us <= hi + 1e-6)
    active = bool(np.any(np.isclose(Us, lo, atol=1e-6) | np.isclose(Us, hi, atol=1e-6)))
    assert active, "the offset should ask for more than the bounds allow"
    # 30 Hz/s at the hover speed (64.4 Hz) is 2 c_t w dw/dt = 4.5 N/s
    np.testing.assert_allclose(model.thrust_rate_bounds(hover_thrusts(robot))[1],
                               2 * 11.75e-4 * np.sqrt(hover_thrusts(robot) / 11.75e-4) * 30.0)


# ----------------------------------------------------------------------------- kernels
@pytest.mark.parametrize("use_impedance", [True, False])
def test_condensing_kernels_match_the_dense_recursion(use_impedance):
    """condense_into and forward_update (which never form S) against the textbook dense
    condensing: S_{k+1} = A_k S_k + [0 .. B_k .. 0], c_{k+1} = A_k c_k + g_k, the
    residual rows sw * (r_k + C_k (c_k + S_k du)), the states Xg + c + S du."""
    from apc_drake.nmpc import condensing as kernels
    rng = np.random.default_rng(3)
    ocp = OcpModel(ROBOT, NmpcConfig(), ImpedanceConfig(), use_impedance)
    N, nx, nu = ocp.N, ocp.nx, ocp.nu
    A = rng.normal(size=(N, nx, nx)) * 0.3
    A[:, :, 5] = 0.0                                    # exact zeros are skipped: keep some
    B = rng.normal(size=(N, nx, nu))
    Xg = rng.normal(size=(N + 1, nx))
    Ug = rng.normal(size=(N, nu))
    Fx = Xg[1:] + 0.01 * rng.normal(size=(N, nx))
    e0 = 0.01 * rng.normal(size=nx)
    C = rng.normal(size=(N + 1, 18, nx))
    r = rng.normal(size=(N + 1, 18))
    rows = np.array([0, 1, 2, 3, 4, 5, 9, 10, 11, 12, 13, 14])
    sw = rng.uniform(0.5, 2.0, size=rows.size)
    m = rows.size
    # the dense reference
    S = np.zeros((N + 1, nx, N * nu))
    c = np.zeros((N + 1, nx))
    c[0] = e0
    for k in range(N):
        S[k + 1] = A[k] @ S[k]
        S[k + 1][:, k * nu:(k + 1) * nu] = B[k]
        c[k + 1] = A[k] @ c[k] + Fx[k] - Xg[k + 1]
    L_ref = np.vstack([sw[:, None] * (C[k][rows] @ S[k]) for k in range(N + 1)])
    l_ref = np.concatenate([sw * (r[k][rows] + C[k][rows] @ c[k]) for k in range(N + 1)])
    # the kernels
    M = np.zeros(((N + 1) * m, N * nu))
    cvec = np.zeros((N + 1) * m)
    cfree = np.empty((N + 1, nx))
    kernels.condense_into(A, B, Fx, Xg, e0, C, r, rows, sw, nu, np.empty((2, nx, N * nu)),
                          cfree, M, cvec)
    np.testing.assert_allclose(cfree, c, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(M, L_ref, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(cvec, l_ref, rtol=1e-10, atol=1e-10)
    du = rng.normal(size=N * nu)
    Xn, Un = np.empty_like(Xg), np.empty_like(Ug)
    kernels.forward_update(A, B, Fx, Xg, Ug, e0, du, X.q.start, Xn, Un)
    X_ref = Xg + c + S @ du
    X_ref[:, X.q] /= np.linalg.norm(X_ref[:, X.q], axis=1, keepdims=True)
    np.testing.assert_allclose(Xn, X_ref, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(Un, Ug + du.reshape(N, nu), rtol=0, atol=1e-15)


@pytest.mark.parametrize("use_impedance", [True, False])
def test_shift_matches_interpolation_and_one_model_step(use_impedance):
    """The compiled shift against its definition: nodes moved a fraction toward the next,
    the last toward one step of the prediction model (OcpModel.step), then normalized."""
    from apc_drake.nmpc.rti import shift
    rng = np.random.default_rng(5)
    ocp = OcpModel(ROBOT, NmpcConfig(), ImpedanceConfig(), use_impedance)
    x0 = hover_state(offset=(0.05, -0.02, 0.01), force=(-2.0, 0.5, 0.0))
    if use_impedance:
        x0 = np.concatenate((x0, 0.01 * rng.normal(size=6)))
    Xs = np.tile(x0, (ocp.N + 1, 1)) + 0.01 * rng.normal(size=(ocp.N + 1, ocp.nx))
    Us = rng.normal(size=(ocp.N, ocp.nu))
    dt = 0.004
    a = dt / ocp.h
    nxt = np.vstack([Xs[1:], ocp.step(Xs[-1:], Us[-1:])])
    X_ref = (1 - a) * Xs + a * nxt
    X_ref[:, X.q] /= np.linalg.norm(X_ref[:, X.q], axis=1, keepdims=True)
    U_ref = np.vstack([(1 - a) * Us[:-1] + a * Us[1:], Us[-1:]])
    Xsh, Ush = shift(ocp, Xs, Us, dt)
    np.testing.assert_allclose(Xsh, X_ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(Ush, U_ref, rtol=0, atol=1e-15)

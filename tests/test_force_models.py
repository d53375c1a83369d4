"""The contact-force models of the prediction (``nmpc.force_model``): each model's
predicted force against an independent computation (the analytic exponential, the
surface estimator's Kelvin-Voigt force, a hand formula), generated derivatives against
Drake AutoDiffXd (1e-10), the config checks, the controller's ports, and a short closed
loop per non-default model."""

import numpy as np
import pytest

from apc_drake.config import (FORCE_MODELS, ConfigError, ImpedanceConfig, NmpcConfig,
                              RobotConfig, load_scenario)
from apc_drake.hexarotor.model import X
from apc_drake.nmpc import codegen
from apc_drake.nmpc.models import force
from apc_drake.nmpc.ocp import (NO_SURFACE, PREDICTION_MODELS, OcpModel,
                                environment_parameters, prediction_model_name)
from apc_drake.sensing.surface import SURFACE_FIELDS, predicted_force
from autodiff import (assert_dynamics_jacobians_match_autodiff,
                      assert_residual_jacobians_match_autodiff,
                      assert_rk4_sensitivities_match_autodiff, random_states)
from conftest import ROOT

ROBOT = RobotConfig(tool_offset=[0.4, 0.05, -0.1])
IMPEDANCE = ImpedanceConfig(apparent_mass=1.3, damping_ratio=0.7)
# a tilted surface near the states below: normal into it, a point, k, d (estimator units)
N_IN = np.array([0.9, 0.1, -0.3]) / np.linalg.norm([0.9, 0.1, -0.3])
SURFACE = np.concatenate([N_IN, [0.45, 0.02, 1.0], [2.0e4, 80.0], np.zeros(6)])


def _ocp(force_model, use_impedance, surface=SURFACE, **nmpc):
    ocp = OcpModel(ROBOT, NmpcConfig(force_model=force_model, **nmpc), IMPEDANCE,
                   use_impedance=use_impedance)
    if ocp.uses_surface and surface is not None:
        ocp.set_surface(surface)
    return ocp


def _states(rng, n, nx, near_surface=False, eps=1e-3):
    def near(Xs):        # penetrations of a few smoothing widths, in and out of contact
        c = SURFACE[3:6]
        tangent = rng.normal(size=(n, 3)) * 0.05
        tangent -= np.outer(tangent @ N_IN, N_IN)
        Xs[:, X.p] = c + tangent + np.outer(rng.uniform(-4, 8, n) * eps, N_IN)
        Xs[:, X.v] *= 0.05

    return random_states(rng, n, nx, adjust=near if near_surface else None)


def test_the_force_models_are_the_config_values_and_the_table_picks_the_model():
    assert set(force.FORCE_MODELS) == set(FORCE_MODELS)
    assert set(PREDICTION_MODELS) == {prediction_model_name(True),
                                      prediction_model_name(False)}
    for fm in FORCE_MODELS:
        for imp in (True, False):
            ocp = _ocp(fm, imp)
            assert ocp.model.NX == ocp.nx == (28 if imp else 22)
            assert ocp.model.NP == ocp.params.size


@pytest.mark.parametrize("use_impedance", [True, False], ids=["pac", "tracking"])
def test_constant_holds_and_decaying_follows_the_analytic_exponential(rng, use_impedance):
    """f(t) = f0 exp(-t / tau) (decaying) and f(t) = f0 (constant), through the
    generated RK4 step of the whole model."""
    tau, h, steps = 0.3, 0.005, 120
    const = _ocp("constant", use_impedance)
    dec = _ocp("decaying", use_impedance, force_time_constant=tau)
    Xs, Us = _states(rng, 4, const.nx)
    Xs[:, X.v] *= 0.1                     # a gentle motion over 0.6 s
    Us *= 0.01
    xc, xd = Xs.copy(), Xs.copy()
    for _ in range(steps):
        xc = const.step(xc, Us, h)
        xd = dec.step(xd, Us, h)
    np.testing.assert_array_equal(xc[:, X.f], Xs[:, X.f])
    expected = Xs[:, X.f] * np.exp(-h * steps / tau)
    np.testing.assert_allclose(xd[:, X.f], expected, rtol=1e-8)
    assert np.max(np.abs(xd[:, X.f])) < 0.2 * np.max(np.abs(Xs[:, X.f]))


@pytest.mark.parametrize("use_impedance", [True, False], ids=["pac", "tracking"])
def test_decaying_and_environment_enter_the_equations_as_their_predicted_force(
        rng, use_impedance):
    """The dynamics of a force model at x equal the constant model's at x with the
    force state replaced by the model's predicted force: the state itself (decaying),
    the hand formula :meth:`OcpModel.predicted_force` (environment, NumPy, not the
    generated code), in eq. 2a, 2b and (PAC) eq. 5."""
    const = _ocp("constant", use_impedance)
    for fm in ("decaying", "environment"):
        ocp = _ocp(fm, use_impedance)
        Xs, Us = _states(rng, 12, ocp.nx, near_surface=fm == "environment",
                         eps=ocp.params[ocp._force][-1] if ocp.uses_surface else 1e-3)
        F = ocp.predicted_force(Xs)
        if fm == "environment":
            assert np.any(np.linalg.norm(F, axis=1) > 1.0)           # in contact
            assert np.any(np.linalg.norm(F, axis=1) < 1e-3)          # and out of it
        for i in range(len(Xs)):
            xdot, A, B = np.empty(ocp.nx), np.zeros((ocp.nx,) * 2), np.zeros((ocp.nx, 6))
            ocp.model.dynamics_jacobian(Xs[i], Us[i], ocp.params, xdot, A, B)
            x = Xs[i].copy()
            x[X.f] = F[i]
            ref = np.empty(ocp.nx)
            const.model.dynamics_jacobian(x, Us[i], const.params, ref, A.copy(), B.copy())
            keep = np.r_[0:X.f.start, X.f.stop:ocp.nx]
            np.testing.assert_allclose(xdot[keep], ref[keep], rtol=1e-11, atol=1e-11)
            expected_fdot = -Xs[i, X.f] / ocp.nmpc.force_time_constant \
                if fm == "decaying" else np.zeros(3)
            np.testing.assert_allclose(xdot[X.f], expected_fdot, rtol=1e-13)


def test_the_environment_force_is_the_estimators_kelvin_voigt_force():
    """Deep in contact the predicted force is the surface estimator's
    :func:`predicted_force` for the prediction's (capped) surface, to within the stated
    smoothing bound k eps ln 2; well outside contact it is zero; at the surface it
    starts smoothly (before the contact)."""
    ocp = _ocp("environment", True)
    p = ocp.params[ocp._force]
    n, c, (k, d, eps) = p[0:3], p[3:6], p[6:9]
    assert k == pytest.approx(ROBOT.mass / ocp.h ** 2)         # capped, omega h = 1
    assert d == pytest.approx(80.0 * k / 2.0e4)                 # d / k kept
    assert k * eps * np.log(2.0) == pytest.approx(ocp.nmpc.contact_smoothing)
    capped = np.concatenate([n, c, [k, d]])
    Xs = np.zeros((7, ocp.nx))
    Xs[:, X.q.start] = 1.0
    depths = np.array([-20, -5, 0.0, 2, 10, 20, 40]) * eps
    Xs[:, X.p] = c + np.outer(depths, n)
    Xs[:, X.v] = np.outer([0.0, 0.1, 0.0, 0.05, -0.02, 0.0, 0.01], n)
    F = ocp.predicted_force(Xs)
    for i, depth in enumerate(depths):
        exact = predicted_force(capped, Xs[i, X.p], Xs[i, X.v])
        if depth >= 10 * eps:
            np.testing.assert_allclose(F[i], exact, atol=k * eps * np.log(2) + 1e-9)
        if depth <= -20 * eps:
            assert np.linalg.norm(F[i]) < 1e-8
    assert 0.0 < np.linalg.norm(F[2]) <= k * eps * np.log(2)   # at the surface, already
    assert np.linalg.norm(F[1]) > 0.0                          # approaching: before contact
    # the generated model agrees with the hand formula (through eq. 2a)
    xdot, A, B = np.empty(ocp.nx), np.zeros((ocp.nx,) * 2), np.zeros((ocp.nx, 6))
    const = _ocp("constant", True)
    for i in range(len(Xs)):
        ocp.model.dynamics_jacobian(Xs[i], np.zeros(6), ocp.params, xdot, A, B)
        x = Xs[i].copy()
        x[X.f] = F[i]
        ref = np.empty(ocp.nx)
        const.model.dynamics_jacobian(x, np.zeros(6), const.params, ref, A.copy(), B.copy())
        np.testing.assert_allclose(xdot[X.v], ref[X.v], rtol=1e-11, atol=1e-11)


def test_environment_parameters_cap_the_stiffness_and_damping_and_refuse_a_degenerate_surface():
    s = np.r_[[0.0, 2.0, 0.0], [0.1, 0.2, 0.3], [100.0, 4.0]]
    p = environment_parameters(s, mass=2.0, h=0.1, omega_h=1.0, smoothing=0.3)
    np.testing.assert_allclose(p[0:3], [0, 1, 0])              # normalized
    np.testing.assert_allclose(p[6:8], [100.0, 4.0])           # below the cap: as given
    p = environment_parameters(np.r_[s[:6], 1e4, 40.0], 2.0, 0.1, 1.0, 0.3)
    np.testing.assert_allclose(p[6:9], [200.0, 0.8, 0.3 / (200.0 * np.log(2))])
    # an estimate at a stiffness floor with a large damping (seen in a wall Monte Carlo):
    # the damping capped at m omega_h / h, where RK4 follows the contact's decay
    p = environment_parameters(np.r_[s[:6], 1.0, 238.0], 2.0, 0.1, 1.0, 0.3)
    np.testing.assert_allclose(p[6:8], [1.0, 20.0])

    def rk4_growth(k, d, m=2.0, h=0.1):
        """The largest |R(h lambda)| of RK4 over the eigenvalues of m x'' + d x' + k x."""
        z = h * np.roots([m, d, k]).astype(complex)
        return np.abs(1 + z + z ** 2 / 2 + z ** 3 / 6 + z ** 4 / 24).max()

    assert rk4_growth(1.0, 238.0) > 10.0            # uncapped: one step amplifies
    assert rk4_growth(*p[6:8]) < 1.0                 # capped: it decays, as the contact
    for bad in (np.r_[[0.0, 0, 0], s[3:]], np.r_[s[:6], 0.0, 1.0], np.full(8, np.nan)):
        np.testing.assert_array_equal(environment_parameters(bad, 2.0, 0.1, 1.0, 0.3)[:6],
                                      NO_SURFACE[:6])
    with pytest.raises(ValueError, match="environment"):
        _ocp("constant", True).set_surface(SURFACE)


def test_a_surface_that_is_not_credible_gives_the_held_force_and_a_credible_one_is_used():
    """The guard's fallback: an estimate the estimator marks not credible (the Monte
    Carlo's collapsed one: k at 1 N/m, the surface 11 m before the face) is not used;
    the prediction holds the measured force (``constant``'s prediction) at the tool,
    within the smoothing, and over +-5 cm of motion; a credible estimate is used as
    given; without the tool and the force, no contact is predicted."""
    from apc_drake.nmpc import ocp as ocp_module
    from apc_drake.nmpc.ocp import held_force_surface

    assert ocp_module._CREDIBLE == SURFACE_FIELDS.index("credible")
    col = {name: i for i, name in enumerate(SURFACE_FIELDS)}
    good = np.zeros(len(SURFACE_FIELDS))
    good[0:8] = [1.0, 0.0, 0.0, 0.4473, 0.0, 1.0, 2.0e4, 80.0]
    good[col["credible"]] = 1.0
    collapsed = good.copy()
    collapsed[3], collapsed[col["k"]], collapsed[col["d"]] = -10.78, 1.0, 489.7
    collapsed[col["credible"]] = 0.0
    tool, measured = np.array([0.4556, 0.01, 1.0]), np.array([-1.05, 0.02, 0.0])
    for use_impedance in (True, False):
        ocp = _ocp("environment", use_impedance, surface=None)
        ocp.set_surface(good, tool, measured)
        np.testing.assert_allclose(ocp.params[ocp._force], environment_parameters(
            good[:8], ocp.P.mass, ocp.h, 1.0, 0.3))            # credible: used as given
        ocp.set_surface(collapsed, tool, measured)
        np.testing.assert_allclose(ocp.params[ocp._force], environment_parameters(
            held_force_surface(tool, measured), ocp.P.mass, ocp.h, 1.0, 0.3))
        Xs = np.zeros((3, ocp.nx))
        Xs[:, X.p] = tool + np.outer([0.0, -0.05, 0.05], [1.0, 0.0, 0.0])
        f = ocp.predicted_force(Xs)
        np.testing.assert_allclose(f[0], measured, atol=0.3)       # the smoothing, 0.3 N
        np.testing.assert_allclose(f[1:], f[[0, 0]], atol=0.06)    # held over 10 cm
        # the collapsed estimate itself would predict 489.7 N s/m (capped) against any
        # motion, and a force 11 m from the face: what the fallback removes
        ocp.set_surface(collapsed, None, None)
        np.testing.assert_array_equal(ocp.params[ocp._force][:6], NO_SURFACE[:6])
    # a surface vector without the flag (the first 8 or 14 entries) is used as given
    np.testing.assert_allclose(environment_parameters(collapsed[:14], 2.0, 0.1, 1.0, 0.3)[3],
                               -10.78)
    np.testing.assert_array_equal(held_force_surface(tool, np.zeros(3)), NO_SURFACE)


CASES = [(fm, imp) for fm in ("decaying", "environment") for imp in (True, False)]


@pytest.mark.parametrize("fm,use_impedance", CASES)
def test_generated_derivatives_of_the_force_models_match_autodiff(rng, fm, use_impedance):
    ocp = _ocp(fm, use_impedance)
    name = prediction_model_name(use_impedance)
    f, res = codegen.generic_functions(PREDICTION_MODELS[name].definition(fm))
    eps = ocp.params[ocp._force][-1] if ocp.uses_surface else 1e-3
    Xs, Us = _states(rng, ocp.N, ocp.nx, near_surface=fm == "environment", eps=eps)
    # (each derivative relative to the largest entry of its whole gradient, as before)
    assert_dynamics_jacobians_match_autodiff(ocp, f, Xs, Us, whole_scale=True)
    _, Ax, _ = assert_rk4_sensitivities_match_autodiff(ocp, f, Xs, Us, whole_scale=True)
    if fm == "environment":       # the contact is in the derivatives: dv/dp along n
        assert np.max(np.abs(Ax[:, X.v, X.p])) > 0.1
    refs = np.zeros((len(Xs), 19))
    refs[:, 9] = 1.0
    assert_residual_jacobians_match_autodiff(ocp, res, Xs, refs)


@pytest.mark.parametrize("snippet,field", [
    ("{nmpc: {force_model: held}}", "nmpc.force_model"),
    ("{nmpc: {force_model: decaying, force_time_constant: 0.02}}",
     "nmpc.force_time_constant"),
    ("{nmpc: {force_time_constant: 0.0}}", "nmpc.force_time_constant"),
    ("{nmpc: {contact_omega_h: 3.0}}", "nmpc.contact_omega_h"),
    ("{nmpc: {contact_smoothing: -1.0}}", "nmpc.contact_smoothing"),
])
def test_bad_force_model_values_are_a_config_error_naming_the_field(snippet, field):
    with pytest.raises(ConfigError, match=field):
        load_scenario(overrides=[snippet])


def test_the_default_and_the_shipped_scenarios_keep_the_constant_model():
    assert NmpcConfig().force_model == "constant"
    for name in ("wall_push", "free_flight_pulse", "robustness_wall"):
        assert load_scenario(ROOT / "diagrams" / f"{name}.yaml").nmpc.force_model == "constant"


@pytest.mark.parametrize("kind", ["pac", "sota"])
def test_only_the_environment_controller_has_a_surface_port(kind):
    from apc_drake.control.blocks import make_controller

    for fm, has in (("constant", False), ("environment", True)):
        c = make_controller(kind, ROBOT, NmpcConfig(force_model=fm), IMPEDANCE)
        names = [c.get_input_port(i).get_name() for i in range(c.num_input_ports())]
        assert names[:4] == ["estimated_state", "thrust", "contact_force", "reference"]
        assert ("surface" in names) == has
        if has:
            assert c.GetInputPort("surface").size() == len(SURFACE_FIELDS)


def _short_wall_push(fm, controller="pac"):
    from apc_drake.scenarios.run import run

    s = load_scenario(ROOT / "diagrams" / "wall_push.yaml", overrides=[
        f"{{controller: {controller}, nmpc: {{force_model: {fm}}}, "
        "simulation: {duration: 3.0}}"])
    return s, run(s, progress=False)


@pytest.mark.slow
def test_decaying_on_the_wall_push_predicts_a_decaying_force():
    """A short wall push (impact included) with PAC and ``decaying``: no failed QP, the
    contact made, and the logged prediction's force decays node by node as one RK4
    step of f_dot = -f / tau does."""
    s, result = _short_wall_push("decaying")
    m = result.metrics
    assert not m["crashed"] and m["qp_failures"] == 0
    assert m["first_contact_time"] is not None and m["peak_force"] > 5.0
    pred = result.signals["prediction"].data.reshape(len(result.signals["prediction"].t),
                                                     s.nmpc.num_intervals + 1, -1)
    f = pred[:, :, X.f.start]
    z = s.nmpc.interval / s.nmpc.force_time_constant
    rk4 = 1 - z + z ** 2 / 2 - z ** 3 / 6 + z ** 4 / 24
    pressed = np.abs(f[:, 0]) > 0.5
    assert pressed.sum() >= 5
    np.testing.assert_allclose(f[pressed, 1:], f[pressed, :-1] * rk4, rtol=1e-9, atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["pac", "sota"])
def test_environment_on_the_wall_push_reads_the_estimated_surface(controller):
    """A short wall push with ``environment`` and the estimator's prior 2 cm short of
    the wall: the estimator is in the loop although ``surface_estimator.enabled`` is
    false, the contact is made and the wall found, no QP fails, and the controller's prediction parameters are those of the estimate it
    read at its last update."""
    from pydrake.common import RandomGenerator
    from pydrake.systems.analysis import Simulator

    from apc_drake.control.blocks import SOLVER_STATUS_FIELDS, nmpc_systems
    from apc_drake.scenarios.build import build_closed_loop

    s = load_scenario(ROOT / "diagrams" / "wall_push.yaml", overrides=[
        f"{{controller: {controller}, nmpc: {{force_model: environment}}, "
        "surface_estimator: {point: [0.43, 0.0, 1.0]}}"])     # the prior 2 cm short
    assert not s.surface_estimator.enabled
    loop = build_closed_loop(s)
    sim = Simulator(loop.diagram)
    # the scenario's noise, as run() draws it: RandomSource's default seeds come from a
    # process-wide counter, so without this the noise depends on what ran before
    loop.diagram.SetRandomContext(sim.get_mutable_context(), RandomGenerator(s.random_seed))
    sim.Initialize()
    sim.AdvanceTo(5.0)
    ctx = sim.get_context()
    estimator = loop.diagram.GetSubsystemByName("surface_estimator")
    surface = estimator.GetOutputPort("surface").Eval(
        estimator.GetMyContextFromRoot(ctx))
    assert surface[SURFACE_FIELDS.index("updates")] >= 1          # it found the wall
    assert surface[3] == pytest.approx(s.wall.face_x, abs=2e-3)
    force = loop.loggers["force"].FindLog(ctx).data()
    assert np.max(np.abs(force[0])) > 5.0                         # the impact
    status = loop.loggers["solver_status"].FindLog(ctx).data()[:, -1]
    assert status[SOLVER_STATUS_FIELDS.index("failures")] == 0
    ocp = nmpc_systems(loop.controller)[0].ocp
    # read at its last update (4.996 s), one estimator update before the one evaluated
    # here, over which a steady contact moves the estimate by far less than these
    expected = environment_parameters(surface, s.robot.mass, ocp.h, s.nmpc.contact_omega_h,
                                      s.nmpc.contact_smoothing)
    np.testing.assert_allclose(ocp.params[ocp._force], expected, rtol=1e-2, atol=1e-4)

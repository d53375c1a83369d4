"""The Drake plant: allocation, Propeller wrenches, the cross-model test, hover, actuators."""

import numpy as np
import pytest
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from apc_drake.config import GRAVITY, ConfigError, RobotConfig, Scenario, load_scenario
from apc_drake.hexarotor.allocation import (RobotModel, allocation_condition_number,
                                            allocation_matrices, hover_thrusts, push_capacity)
from apc_drake.config import NmpcConfig
from apc_drake.hexarotor.model import X
from apc_drake.nmpc.ocp import OcpModel
from apc_drake.hexarotor.rotation import quat_to_rotation
from apc_drake.hexarotor.plant import (HEXAROTOR_URL, RotorActuators, add_hexarotor_plant,
                                       make_parser, models_dir)
from apc_drake.scenarios.station import make_hexarotor_station
from conftest import ROOT


def test_allocation_full_rank_and_hover():
    r = RobotConfig()
    G_f, G_tau = allocation_matrices(r)
    G = np.vstack([G_f, G_tau])
    assert np.linalg.matrix_rank(G) == 6
    assert allocation_condition_number(r) == pytest.approx(np.linalg.cond(G))
    assert allocation_condition_number(r) < 10.0
    gamma = hover_thrusts(r)
    np.testing.assert_allclose(G_f @ gamma, [0, 0, r.mass * GRAVITY], atol=1e-9)
    np.testing.assert_allclose(G_tau @ gamma, 0.0, atol=1e-9)
    # symmetric hover: each rotor carries m g / (6 cos(tilt))
    np.testing.assert_allclose(gamma, r.mass * GRAVITY / (6 * np.cos(np.deg2rad(20.0))))


def test_spin_directions_add_drag_to_tilt_yaw():
    r = RobotConfig()
    G_f, G_tau = allocation_matrices(r)
    no_drag = RobotConfig(drag_coefficient=1e-12)
    _, G_tau_tilt = allocation_matrices(no_drag)
    # for every rotor the drag torque about z has the sign of the tilt-induced yaw torque
    assert np.all(np.sign(G_tau[2]) == np.sign(G_tau_tilt[2]))
    assert np.all(np.abs(G_tau[2]) > np.abs(G_tau_tilt[2]))


def test_push_capacity_matches_method_fact():
    r = RobotConfig()
    cap = push_capacity(r)
    assert cap == pytest.approx(5.4, abs=0.05)
    # about +0.5 N per degree of nose-down pitch
    assert push_capacity(r, pitch_deg=1.0) - cap == pytest.approx(0.5, abs=0.1)
    # the binding limit is the minimum rotor speed: raising thrust_max changes nothing
    bigger = RobotConfig(rotor_speed_max=150.0)
    assert push_capacity(bigger) == pytest.approx(cap, rel=1e-6)


def _continuous_plant(scenario=None):
    scenario = scenario or Scenario()
    builder = DiagramBuilder()
    hx = add_hexarotor_plant(builder, scenario.robot, MultibodyPlantConfig(time_step=0.0))
    return builder.Build(), hx


def test_propeller_wrenches_equal_allocation(rng):
    r = RobotModel.from_config(RobotConfig())
    diagram, hx = _continuous_plant()
    G_f, G_tau = r.G_f, r.G_tau
    for _ in range(5):
        context = diagram.CreateDefaultContext()
        gamma = rng.uniform(r.thrust_min, r.thrust_max, 6)
        prop_ctx = hx.propeller.GetMyContextFromRoot(context)
        hx.propeller.get_command_input_port().FixValue(prop_ctx, gamma)
        forces = hx.propeller.get_spatial_forces_output_port().Eval(prop_ctx)
        F = np.zeros(3)
        tau = np.zeros(3)
        for applied in forces:   # body at the identity pose: W = B
            assert applied.body_index == hx.body.index()
            p = applied.p_BoBq_B
            F += applied.F_Bq_W.translational()
            tau += applied.F_Bq_W.rotational() + np.cross(p, applied.F_Bq_W.translational())
        np.testing.assert_allclose(F, G_f @ gamma, atol=1e-12)
        np.testing.assert_allclose(tau, G_tau @ gamma, atol=1e-12)


def test_multibody_plant_matches_prediction_model(rng):
    """Cross-model test: MultibodyPlant + Propeller + tool force against eq. 2a / 2b, as
    the NMPC evaluates them (the generated code of the prediction model)."""
    scenario = Scenario()
    diagram, hx = _continuous_plant(scenario)
    plant = hx.plant
    ocp = OcpModel(scenario.robot, NmpcConfig())
    P = ocp.P
    for _ in range(10):
        context = diagram.CreateDefaultContext()
        pc = plant.GetMyContextFromRoot(context)
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w_B = rng.normal(size=3)
        gamma = rng.uniform(0.5, 12.0, 6)
        f = rng.normal(size=3) * 5.0
        R = quat_to_rotation(q)
        plant.SetPositions(pc, np.r_[q, rng.normal(size=3)])
        plant.SetVelocities(pc, np.r_[R @ w_B, rng.normal(size=3)])
        hx.propeller.get_command_input_port().FixValue(
            hx.propeller.GetMyContextFromRoot(context), gamma)
        hx.applier.GetInputPort("force").FixValue(
            hx.applier.GetMyContextFromRoot(context), f)
        vdot = diagram.EvalTimeDerivatives(context).get_generalized_velocity().CopyToVector()
        alpha_W, a_WB = vdot[:3], vdot[3:]
        o_W = R @ P.o_BE
        w_W = R @ w_B
        a_WE = a_WB + np.cross(alpha_W, o_W) + np.cross(w_W, np.cross(w_W, o_W))
        x = np.zeros(X.size)
        x[X.q], x[X.w], x[X.gamma], x[X.f] = q, w_B, gamma, f
        xdot = np.empty(X.size)
        ocp.model.dynamics_jacobian(x, np.zeros(6), ocp.params, xdot, np.zeros((22, 22)),
                                    np.zeros((22, 6)))
        a, w_dot = xdot[None, X.v], xdot[None, X.w]
        np.testing.assert_allclose(a[0], a_WE, atol=1e-9)
        np.testing.assert_allclose(w_dot[0], R.T @ alpha_W, atol=1e-9)


def test_plant_gravity_matches_model_constant():
    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlant(MultibodyPlantConfig(), builder)
    plant.Finalize()
    g = plant.gravity_field().gravity_vector()
    assert -g[2] == pytest.approx(GRAVITY)


def test_shipped_sdf_loads_by_package_url_and_matches_config():
    """models/hexarotor.sdf through package:// holds the default robot's numbers."""
    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlant(MultibodyPlantConfig(), builder)
    (model,) = make_parser(plant).AddModels(url=HEXAROTOR_URL)
    plant.Finalize()
    context = plant.CreateDefaultContext()
    r = RobotConfig()
    body = plant.GetBodyByName("body", model)
    tip = plant.GetBodyByName("tool_tip", model)
    total = plant.CalcTotalMass(context)
    assert total == pytest.approx(r.mass)
    com = plant.CalcCenterOfMassPositionInWorld(context)
    np.testing.assert_allclose(com, 0.0, atol=1e-9)
    M = plant.CalcSpatialInertia(context, body.body_frame(), [body.index(), tip.index()])
    np.testing.assert_allclose(M.CalcRotationalInertia().CopyToFullMatrix3(),
                               np.diag(r.inertia), atol=1e-9)
    X_BE = plant.GetJointByName("ft_sensor", model).frame_on_parent().GetFixedPoseInBodyFrame()
    np.testing.assert_allclose(X_BE.translation(), r.tool_offset)


def test_hover_holds_position_for_5_s():
    """The station without sensors, rotors held at the hover thrusts: the robot stays."""
    scenario = load_scenario(overrides=["{simulation: {duration: 5.0}}"])
    station = make_hexarotor_station(scenario)
    context = station.CreateDefaultContext()
    station.GetInputPort("thrust_rate_command").FixValue(context, np.zeros(6))
    station.GetInputPort("external_force").FixValue(context, np.zeros(3))
    simulator = Simulator(station, context)
    simulator.AdvanceTo(5.0)
    state = station.GetOutputPort("plant_state").Eval(context)
    assert np.linalg.norm(state[4:7] - scenario.simulation.initial_position) < 1e-3
    np.testing.assert_allclose(station.GetOutputPort("true_force").Eval(context), 0.0)
    # without sensors the controllers' ports carry the truth
    np.testing.assert_array_equal(station.GetOutputPort("estimated_state").Eval(context),
                                  station.GetOutputPort("true_state").Eval(context))
    # the FT joint at hover: the body holds the tool tip up, in E (= W here)
    plant = station.GetSubsystemByName("plant")
    ft = station.GetSubsystemByName("ft_wrench")
    m_tip = plant.GetBodyByName("tool_tip").default_mass()
    np.testing.assert_allclose(ft.get_output_port().Eval(ft.GetMyContextFromRoot(context))[3:],
                               [0, 0, m_tip * GRAVITY], atol=1e-6)
    assert m_tip == pytest.approx(scenario.sensors.ft.tool_mass)


def test_robot_section_must_match_the_sdf():
    """The plant's mass properties are the SDF's: a robot section that disagrees is a
    configuration error naming the fields, not a silently different plant."""
    scenario = load_scenario(overrides=["{robot: {mass: 3.0, tool_offset: [0.45, 0, 0]}}"])
    with pytest.raises(ConfigError, match=r"robot\.mass .*robot\.tool_offset"):
        make_hexarotor_station(scenario)


def test_editing_the_sdf_changes_the_plant(tmp_path, monkeypatch):
    """A model folder with a heavier body: the plant follows the file, and the check
    against the robot section says so."""
    for name in ("package.xml", "wall.sdf", "hexarotor.sdf"):
        text = (models_dir() / name).read_text()
        if name == "hexarotor.sdf":
            text = text.replace("<mass>2.78</mass>", "<mass>3.08</mass>", 1)
        (tmp_path / name).write_text(text)
    monkeypatch.setenv("APC_DRAKE_MODELS", str(tmp_path))
    with pytest.raises(ConfigError, match="model has 3.1 kg"):
        make_hexarotor_station(load_scenario())
    # the same file without the check: the plant really is 0.3 kg heavier
    builder = DiagramBuilder()
    hx = add_hexarotor_plant(builder, RobotConfig(), MultibodyPlantConfig(), check_model=False)
    assert hx.plant.CalcTotalMass(hx.plant.CreateDefaultContext()) == pytest.approx(3.1)


def _run_actuator(robot, commands, period=1e-3, act=None):
    """Thrust after each periodic update, one command per update (of ``act``, by default
    a RotorActuators)."""
    act = RotorActuators(robot, period) if act is None else act
    simulator = Simulator(act)
    context = simulator.get_mutable_context()
    out = []
    for k, u in enumerate(commands):
        act.get_input_port().FixValue(context, u)
        simulator.AdvanceTo((k + 0.5) * period)   # processes the update at t = k * period
        out.append(act.get_output_port().Eval(context).copy())
    return np.array(out)


def test_actuator_respects_limits_under_random_commands(rng):
    for robot in (RobotConfig(), RobotConfig(rotor_acceleration_limits=[-600.0, 600.0])):
        commands = rng.uniform(-500, 500, size=(3000, 6))
        gammas = _run_actuator(robot, commands)
        model = RobotModel.from_config(robot)
        assert np.all(gammas >= model.thrust_min - 1e-12)
        assert np.all(gammas <= model.thrust_max + 1e-12)
        rates = np.diff(gammas, axis=0) / 1e-3
        lo, hi = model.thrust_rate_bounds(gammas[:-1])
        assert np.all(rates >= lo - 1e-6) and np.all(rates <= hi + 1e-6)
        assert np.max(rates) > 0.9 * np.min(hi)  # the bounds are reached, not avoided


def test_actuator_matches_analytic_ramp_and_holds_on_nan():
    robot = RobotConfig()
    u = np.array([10.0, -10.0, 5.0, -5.0, 20.0, -15.0])
    gammas = _run_actuator(robot, [u] * 100)
    t = 1e-3 * np.arange(1, 101)
    expected = hover_thrusts(robot)[None, :] + t[:, None] * u[None, :]
    np.testing.assert_allclose(gammas, expected, atol=1e-12)
    held = _run_actuator(robot, [np.full(6, np.nan)] * 3)
    np.testing.assert_allclose(held[-1], hover_thrusts(robot))


@pytest.mark.parametrize("steps", [1, 3])
def test_delayed_actuators_match_the_shifted_analytic_ramp_and_hold_on_nan(steps):
    """With a control-path delay of ``steps`` periods (Drake's DiscreteTimeDelay in
    front of RotorActuators) a held command ramps the thrust from ``steps`` periods later
    on: before it the thrust holds at hover (zero rate); a non-finite command, delayed
    like any other, then holds the thrust it reached."""
    from apc_drake.hexarotor.plant import make_rotor_actuators

    robot, period = RobotConfig(), 1e-3
    u = np.array([10.0, -10.0, 5.0, -5.0, 20.0, -15.0])
    block = make_rotor_actuators(robot, period, delay_steps=steps)
    assert not isinstance(block, RotorActuators)           # a Diagram with the delay
    commands = [u] * 50 + [np.full(6, np.nan)] * 20
    gammas = _run_actuator(robot, commands, period, block)
    t = period * np.arange(1, 71)                         # after the update at (k - 1) T
    active = np.clip(t - steps * period, 0.0, 50 * period)  # NaN from (50 + steps) T: hold
    expected = hover_thrusts(robot)[None, :] + active[:, None] * u[None, :]
    np.testing.assert_allclose(gammas, expected, atol=1e-12)
    assert np.all(gammas[:steps] == hover_thrusts(robot))


def test_rotor_lag_step_response_is_first_order():
    """A thrust step through the motor + ESC lag: sample for sample the first-order model
    1 - exp(-t / tau), starting in equilibrium at the initial thrust."""
    from apc_drake.hexarotor.plant import make_rotor_lag

    tau, period = 0.03, 0.001
    gamma0 = np.full(6, 4.87)
    lag = make_rotor_lag(tau, period, gamma0)
    sim = Simulator(lag)
    ctx = sim.get_mutable_context()
    lag.get_input_port().FixValue(ctx, gamma0)
    sim.AdvanceTo(0.05)
    np.testing.assert_allclose(lag.get_output_port().Eval(ctx), gamma0, atol=1e-12)
    step = gamma0 + np.arange(1.0, 7.0)
    lag.get_input_port().FixValue(ctx, step)
    t0 = ctx.get_time()
    out = []
    for k in range(1, 200):
        sim.AdvanceTo(t0 + k * period + 1e-9)
        out.append(lag.get_output_port().Eval(ctx).copy())
    out = np.array(out)
    # out[k] is read at t0 + (k + 1) T after k + 2 updates that saw the step (those at
    # t0, ..., t0 + (k + 1) T): 1 - a^(k + 2), a = exp(-T / tau)
    n = np.arange(len(out))[:, None] + 2
    expected = gamma0 + (step - gamma0) * (1.0 - np.exp(-period / tau) ** n)
    np.testing.assert_allclose(out, expected, atol=1e-9)
    # 63 % of the step after one time constant
    i = int(round(tau / period)) - 2
    np.testing.assert_allclose((out[i] - gamma0) / (step - gamma0), 1 - np.exp(-1), atol=1e-9)


def test_rotor_lag_in_closed_loop_costs_tracking():
    """PAC flies with a 40 ms rotor lag it does not model: still stable through a pulse,
    with a larger impedance error than with ideal rotors."""
    from apc_drake.scenarios.run import run

    errors = {}
    for tau in (0.0, 0.04):
        s = load_scenario(ROOT / "diagrams" / "free_flight_pulse.yaml", overrides=[
            f"{{estimation: perfect, simulation: {{duration: 1.5, rotor_time_constant: {tau}}},"
            " external_force: {start: 0.2, end: 1.5}}"])
        m = run(s, progress=False, plots=False).metrics
        assert not m["crashed"]
        errors[tau] = m["e_p_rms_window"]
    assert errors[0.04] > 1.5 * errors[0.0], errors


def test_wrench_applier_applies_the_force_in_w_and_the_torque_rotated_from_e():
    """One ExternallyAppliedSpatialForce on the tool tip at E: the force as given (W), the
    torque rotated from E to W with the tip's pose; an unconnected torque applies none."""
    from pydrake.common.value import AbstractValue
    from pydrake.math import RigidTransform, RollPitchYaw
    from pydrake.multibody.tree import BodyIndex

    from apc_drake.hexarotor.plant import ToolWrenchApplier

    applier = ToolWrenchApplier(BodyIndex(1))
    ctx = applier.CreateDefaultContext()
    R_WE = RollPitchYaw(0.3, -0.5, 1.2).ToRotationMatrix()
    applier.GetInputPort("body_poses").FixValue(ctx, AbstractValue.Make(
        [RigidTransform(), RigidTransform(R_WE, [1.0, 2.0, 3.0])]))
    f_W, tau_E = np.array([-4.0, 0.5, 2.0]), np.array([0.1, -0.2, 0.3])
    applier.GetInputPort("force").FixValue(ctx, f_W)
    (out,) = applier.get_output_port().Eval(ctx)
    assert int(out.body_index) == 1
    np.testing.assert_array_equal(out.p_BoBq_B, np.zeros(3))
    np.testing.assert_array_equal(out.F_Bq_W.translational(), f_W)
    np.testing.assert_array_equal(out.F_Bq_W.rotational(), np.zeros(3))
    applier.GetInputPort("torque").FixValue(ctx, tau_E)
    (out,) = applier.get_output_port().Eval(ctx)
    np.testing.assert_allclose(out.F_Bq_W.rotational(), R_WE.matrix() @ tau_E, atol=1e-15)
    assert not np.allclose(R_WE.matrix() @ tau_E, tau_E)       # the rotation matters here
    np.testing.assert_array_equal(out.F_Bq_W.translational(), f_W)

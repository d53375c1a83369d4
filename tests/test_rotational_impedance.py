"""The rotational impedance about the tool frame: config, the torque path, the external
torque, the baseline's rotational admittance, and closed loops against the analytic
response of the linear mass-spring-damper to a torque pulse."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from apc_drake.config import (ConfigError, FtConfig, ImpedanceConfig,
                              RotationalImpedanceConfig, load_scenario)
from apc_drake.control.blocks import make_admittance_filter, make_controller, rotated_reference
from apc_drake.hexarotor.rotation import (quat_conjugate, quat_exp, quat_log, quat_multiply,
                                          rotation_matrix_one)
from apc_drake.nmpc.ocp import hover_reference
from apc_drake.scenarios.run import run
from apc_drake.sensing.ft import ForcePath
from conftest import DIAGRAMS

TORQUE_PULSE = DIAGRAMS[0].parent / "torque_pulse.yaml"


def _critically_damped(tau, J, K, t):
    """theta(t), theta_dot(t) of J th'' + D th' + K th = tau (D = 2 sqrt(K J)) from rest,
    the torque a step at t = 0: the closed form."""
    wn = np.sqrt(K / J)
    e = np.exp(-wn * t)
    return tau / K * (1 - e * (1 + wn * t)), tau / K * wn ** 2 * t * e


def test_config_defaults_off_and_design_form():
    s = load_scenario()
    assert s.impedance.rotational.enabled is False
    assert s.external_force.torque == [0.0, 0.0, 0.0]
    rot = RotationalImpedanceConfig.from_design(0.4, 3.0, 0.5)
    J, D, K = rot.diagonals()
    np.testing.assert_allclose(K, 0.4 * 9.0)
    np.testing.assert_allclose(D, 2 * 0.5 * np.sqrt(3.6 * 0.4))
    np.testing.assert_allclose(J, 0.4)


@pytest.mark.parametrize("override, field", [
    ("{impedance: {rotational: {inertia: [0.5, 0.5]}}}", "impedance.rotational.inertia"),
    ("{impedance: {rotational: {stiffness: [2.0, -1.0, 2.0]}}}",
     "impedance.rotational.stiffness"),
    ("{impedance: {rotational: {inertia: [], damping: [], stiffness: []}}}",
     "impedance.rotational.apparent_inertia"),
    ("{external_force: {torque: [0.1, 0.0]}}", "external_force.torque"),
    ("{external_force: {torque: [1000.0, 0.0, 0.0]}}", "external_force.torque"),
    ("{sensors: {ft: {torque_deadband: -0.1}}}", "sensors.ft.torque_deadband"),
])
def test_bad_rotational_input_names_the_field(override, field):
    with pytest.raises(ConfigError) as err:
        load_scenario(overrides=[override])
    assert err.value.path == field, (err.value.path, str(err.value))


def test_force_path_torque_removes_the_tip_weight_moment():
    """Statics of the tip written out: the sensor reads the body's wrench on the tip at E;
    the environment's torque about E is minus the reading minus the moment of the tip's
    weight about E.  At a tilted attitude with a torque above the deadband, and inside it."""
    ft = FtConfig()
    path = ForcePath(ft)
    c = path.CreateDefaultContext()
    q = quat_exp(np.array([0.3, -0.4, 0.2]))
    R = rotation_matrix_one(q)
    path.GetInputPort("estimated_state").FixValue(c, np.r_[np.zeros(6), q, np.zeros(3)])
    tau_env = np.array([0.15, -0.3, 0.05])
    weight_E = R.T @ np.array([0.0, 0.0, -ft.tool_mass * 9.81])
    moment_E = np.cross(ft.tool_com, weight_E)          # 1e-3 N m, about E
    T = -tau_env - moment_E
    path.GetInputPort("filtered_wrench").FixValue(c, np.r_[T, np.zeros(3)])
    np.testing.assert_allclose(path.GetOutputPort("measured_torque").Eval(c), tau_env,
                               atol=1e-14)
    # a torque inside the deadband (0.02 N m) on one axis reads zero there
    tau_env = np.array([0.01, -0.3, 0.05])
    path.GetInputPort("filtered_wrench").FixValue(c, np.r_[-tau_env - moment_E, np.zeros(3)])
    np.testing.assert_allclose(path.GetOutputPort("measured_torque").Eval(c),
                               [0.0, -0.3, 0.05], atol=1e-14)
    path.GetInputPort("filtered_wrench").FixValue(c, [np.nan, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(path.GetOutputPort("measured_torque").Eval(c), 0.0)


def test_rotational_admittance_filter_matches_analytic_step_response():
    imp = ImpedanceConfig(rotational=RotationalImpedanceConfig(
        enabled=True, inertia=[0.5, 0.2, 1.0], damping=[2.0, 0.4, 1.0],
        stiffness=[2.0, 0.2, 0.25]))                     # zeta = 1, 1, 1
    tau = np.array([0.1, -0.05, 0.2])
    period = 0.004
    system = make_admittance_filter(imp, period, rotational=True)
    simulator = Simulator(system)
    context = simulator.get_mutable_context()
    system.get_input_port().FixValue(context, tau)
    J, D, K = imp.rotational.diagonals()
    for t in np.arange(1, 300) * period:
        simulator.AdvanceTo(t)
        y = system.get_output_port().Eval(context)
        theta, theta_dot = _critically_damped(tau, J, K, t)
        np.testing.assert_allclose(y[0:3], theta, atol=1e-12)
        np.testing.assert_allclose(y[3:6], theta_dot, atol=1e-12)
        np.testing.assert_allclose(y[6:9], (tau - D * y[3:6] - K * y[0:3]) / J, atol=1e-12)


def test_rotated_reference_is_q_r_times_exp_theta(rng):
    refs = hover_reference([0.4, 0.0, 1.0], 4, q_WB=quat_exp(np.array([0.0, 0.0, 0.7])))
    offset = np.r_[0.03, -0.02, 0.05, 0.1, 0.2, -0.1, 1.0, 2.0, 3.0]
    out = rotated_reference(refs, offset)
    # the rotation from q_r to the new attitude, in the reference's own (tool) axes
    rel = quat_log(quat_multiply(quat_conjugate(refs[:, 9:13]), out[:, 9:13]))
    np.testing.assert_allclose(rel, np.tile(offset[0:3], (4, 1)), atol=1e-14)
    np.testing.assert_allclose(out[:, 13:16], refs[:, 13:16] + offset[3:6], atol=1e-15)
    np.testing.assert_allclose(out[:, 16:19], refs[:, 16:19] + offset[6:9], atol=1e-15)
    np.testing.assert_array_equal(out[:, 0:9], refs[:, 0:9])


def test_controllers_with_the_rotational_impedance_have_the_same_ports():
    s = load_scenario(TORQUE_PULSE)
    pac = make_controller("pac", s.robot, s.nmpc, s.impedance)
    sota = make_controller("sota", s.robot, s.nmpc, s.impedance)
    ports = [[(p.get_name(), p.size()) for p in
              [c.get_input_port(i) for i in range(c.num_input_ports())]
              + [c.get_output_port(i) for i in range(c.num_output_ports())]]
             for c in (pac, sota)]
    assert ports[0] == ports[1]
    assert ("contact_torque", 3) in ports[0] and ("rotational_impedance_state", 6) in ports[0]


def _pulse_run(controller, estimation, duration=1.6, start=0.2):
    s = load_scenario(TORQUE_PULSE, overrides=[
        f"{{controller: {controller}, estimation: {estimation}, "
        f"simulation: {{duration: {duration}}}, "
        f"external_force: {{start: {start}, end: {duration + 1.0}}}}}"])
    return s, run(s, progress=False, plots=False)


@pytest.mark.slow
@pytest.mark.parametrize("estimation", ["perfect", "ukf"])
def test_pac_rotational_impedance_follows_the_analytic_torque_response(estimation):
    """PAC on the torque pulse (0.1 N m about each tool axis from 0.2 s): the ideal
    rotational impedance (the logged LinearSystem) is the closed-form critically damped
    response, and the body's rotation away from the reference, in the tool axes, follows
    it to a few percent of its size, with perfect information and with the sensors (the
    Butterworth filter's 22 ms delay and the deadband make the difference)."""
    s, result = _pulse_run("pac", estimation)
    m, sig = result.metrics, result.signals
    assert not m["crashed"] and m["qp_failures"] == 0
    J, _, K = s.impedance.rotational.diagonals()
    st, ideal = sig["state"], sig["ideal_rotational_impedance"]
    t = st.t[:len(ideal.t)]
    after = np.clip(t - 0.2, 0.0, None)
    analytic = np.array([_critically_damped(np.full(3, 0.1), J, K, a)[0] for a in after])
    ideal_theta = ideal.data[:len(t), 0:3]
    np.testing.assert_allclose(ideal_theta, analytic, atol=2e-6)   # ZOH at the plant step
    q = np.column_stack([st.col(c) for c in ("q_w", "q_x", "q_y", "q_z")])[:len(t)]
    q_r = sig["reference"].data[:len(t), 9:13]
    rotation = quat_log(quat_multiply(quat_conjugate(q_r), q))
    err = np.linalg.norm(rotation - analytic, axis=1)
    size = np.linalg.norm(analytic, axis=1)
    assert size[-1] > 0.06                        # what a rigid attitude would miss
    bound = {"perfect": 0.006, "ukf": 0.012}[estimation]
    assert np.max(err) < bound, (np.max(err), size[-1])
    assert m["e_rot_max_window"] < bound
    assert abs(m["e_rot_rms_window"] - np.sqrt(np.mean(err[t >= 0.2] ** 2))) < 2e-3
    # the tool tip holds its position while the body turns about it
    assert m["e_p_max"] < 3e-3, m["e_p_max"]


@pytest.mark.slow
def test_pac_follows_the_rotational_impedance_better_than_sota():
    """With perfect information, PAC's predicted rotational impedance against the
    baseline's admittance filter plus tracking: e_rot RMS over the pulse window."""
    errors = {}
    for controller in ("pac", "sota"):
        _, result = _pulse_run(controller, "perfect", duration=1.2)
        errors[controller] = result.metrics["e_rot_rms_window"]
    assert errors["pac"] < 0.5 * errors["sota"], errors


def test_pac_rotational_chi_0_is_the_held_torque_response():
    """eq. 6e with the torque: the chi_0 of PAC's k-th step is the previous one propagated
    with [f, tau] held, so from rest under a constant torque it is the closed-form
    response at (k - 1) periods; the output port's value between updates too."""
    from apc_drake.control.blocks import hold_torque, initial_memory
    from apc_drake.hexarotor.allocation import RobotModel
    from apc_drake.nmpc.ocp import OcpModel
    from apc_drake.nmpc.rti import NmpcController

    s = load_scenario(TORQUE_PULSE)
    ocp = OcpModel(s.robot, s.nmpc, s.impedance, use_impedance=True)
    ctl = NmpcController(ocp, 1.0 / s.nmpc.rate)
    m = initial_memory(ctl)
    assert m.chi.shape == (12,)
    x = np.zeros(25)
    x[0:3], x[6], x[13:19] = [0.4, 0.0, 1.0], 1.0, RobotModel.from_config(s.robot).hover_thrust
    tau = np.array([0.1, -0.05, 0.2])
    x[22:25] = tau
    refs = hover_reference(x[0:3], ocp.N + 1)
    J, _, K = s.impedance.rotational.diagonals()
    for k in range(1, 5):
        _, m, _ = ctl.control(m, x, refs)
        m = hold_torque(ocp, m, x)
        theta, theta_dot = _critically_damped(tau, J, K, (k - 1) * ctl.period)
        np.testing.assert_allclose(m.chi[6:9], theta, atol=1e-12)
        np.testing.assert_allclose(m.chi[9:12], theta_dot, atol=1e-12)
        np.testing.assert_allclose(m.chi[0:6], 0.0, atol=1e-15)     # no force
    later = ctl.impedance_at(m, 3 * ctl.period + 0.001, 0.0)
    theta, _ = _critically_damped(tau, J, K, 3 * ctl.period + 0.001)
    np.testing.assert_allclose(later[6:9], theta, atol=1e-12)


def test_sweep_field_choice():
    """``apc sweep --field rotational`` varies impedance.rotational (factors on the base's
    Jbar, eq. 11's form), keeps the translational impedance; the translational sweep keeps
    the rotational one; a base without the rotational impedance is refused."""
    from apc_drake.studies import sweep

    base = load_scenario(TORQUE_PULSE)
    cell = sweep.Cell("sota", 10.0, 0.5, "rotational")
    assert cell.name == "sota_J10_z0.5"
    s = sweep.cell_scenario(base, cell)
    J, D, K = s.impedance.rotational.diagonals()
    np.testing.assert_allclose(J, 5.0)
    np.testing.assert_allclose(K, 5.0 * sweep.NATURAL_FREQUENCY ** 2)
    np.testing.assert_allclose(D, 2 * 0.5 * np.sqrt(K * J))
    assert s.impedance.rotational.enabled and s.impedance.mass == base.impedance.mass
    t = sweep.cell_scenario(base, sweep.Cell("pac", 0.1, 1.0))
    assert t.impedance.apparent_mass == pytest.approx(0.28)
    assert t.impedance.rotational == base.impedance.rotational
    assert [c.name for c in sweep.cells((1.0,), (1.0,), "rotational")] == ["pac_J1_z1",
                                                                           "sota_J1_z1"]
    with pytest.raises(ConfigError, match="impedance.rotational.enabled"):
        sweep.cell_scenario(load_scenario(), cell)
    with pytest.raises(ConfigError, match="field"):
        sweep.run_sweep(base, "/nonexistent", field="yaw")

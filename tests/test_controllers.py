"""Diagram-level tests: controller ports, swapping, the admittance filter, smoke runs."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from apc_drake.config import load_scenario
from apc_drake.control.blocks import make_admittance_filter, make_controller
from apc_drake.hexarotor.model import impedance_diagonals
from apc_drake.nmpc.ocp import REF
from apc_drake.scenarios.build import build_closed_loop
from apc_drake.scenarios.run import run
from conftest import DIAGRAMS


def _ports(system):
    ins = [(system.get_input_port(i).get_name(), system.get_input_port(i).size())
           for i in range(system.num_input_ports())]
    outs = [(system.get_output_port(i).get_name(), system.get_output_port(i).size())
            for i in range(system.num_output_ports())]
    return ins, outs


def test_pac_and_sota_have_the_same_ports():
    scenario = load_scenario()
    pac = make_controller("pac", scenario.robot, scenario.nmpc, scenario.impedance)
    sota = make_controller("sota", scenario.robot, scenario.nmpc, scenario.impedance)
    assert _ports(pac) == _ports(sota)
    names = [n for n, _ in _ports(pac)[0]] + [n for n, _ in _ports(pac)[1]]
    assert names == ["estimated_state", "thrust", "contact_force", "reference", "contact_torque",
                     "thrust_rate_command", "prediction", "solver_status", "impedance_state",
                     "rotational_impedance_state"]
    with pytest.raises(ValueError, match="mpc"):
        make_controller("mpc", scenario.robot, scenario.nmpc, scenario.impedance)


def test_admittance_filter_matches_analytic_step_response():
    scenario = load_scenario(overrides=[
        "{impedance: {mass: [2.0, 2.8, 1.0], damping: [2.0, 11.2, 30.0], "
        "stiffness: [8.0, 11.2, 50.0]}}"])
    M, D, K = impedance_diagonals(scenario.impedance)
    f = np.array([-4.0, 2.0, 1.5])
    period = 0.004
    system = make_admittance_filter(scenario.impedance, period)
    simulator = Simulator(system)
    context = simulator.get_mutable_context()
    system.get_input_port().FixValue(context, f)
    times = np.arange(1, 400) * period
    for k, t in enumerate(times):
        simulator.AdvanceTo(t)   # the update at t itself is handled on the next step
        y = system.get_output_port().Eval(context)
        for i in range(3):
            wn = np.sqrt(K[i] / M[i])
            zeta = D[i] / (2 * np.sqrt(K[i] * M[i]))
            x_ss = f[i] / K[i]
            if zeta < 1:   # underdamped closed form
                wd = wn * np.sqrt(1 - zeta**2)
                e = np.exp(-zeta * wn * t)
                delta = x_ss * (1 - e * (np.cos(wd * t) + zeta * wn / wd * np.sin(wd * t)))
                delta_dot = x_ss * e * (wn**2 / wd) * np.sin(wd * t)
            elif zeta == 1:
                e = np.exp(-wn * t)
                delta = x_ss * (1 - e * (1 + wn * t))
                delta_dot = x_ss * wn**2 * t * e
            else:
                s1 = -wn * (zeta - np.sqrt(zeta**2 - 1))
                s2 = -wn * (zeta + np.sqrt(zeta**2 - 1))
                delta = x_ss * (1 + (s2 * np.exp(s1 * t) - s1 * np.exp(s2 * t)) / (s1 - s2))
                delta_dot = x_ss * s1 * s2 * (np.exp(s1 * t) - np.exp(s2 * t)) / (s1 - s2)
            np.testing.assert_allclose(y[i], delta, atol=1e-10)
            np.testing.assert_allclose(y[3 + i], delta_dot, atol=1e-10)
            np.testing.assert_allclose(y[6 + i], (f[i] - D[i] * y[3 + i] - K[i] * y[i]) / M[i],
                                       atol=1e-10)


@pytest.mark.parametrize("controller", ["pac", "sota"])
def test_swapping_the_controller_builds_and_runs(controller):
    """Either controller in the same diagram, a 4 N push from t = 0 with the sensor chain:
    the tool gives way along -x as the impedance prescribes.  A controller that holds the
    hover thrusts would drift 0.46 m in 0.8 s (e_p about 0.29 m)."""
    scenario = load_scenario(DIAGRAMS[0].parent / "free_flight_pulse.yaml", overrides=[
        f"{{controller: {controller}, simulation: {{duration: 0.8}}, "
        "external_force: {start: 0.0, end: 1.0}}"])
    result = run(scenario, progress=False, plots=False)
    m = result.metrics
    assert not m["crashed"] and m["qp_failures"] == 0
    assert m["controller_steps"] == 200
    ideal = result.signals["ideal_impedance"].col("delta_x")[-1]       # -0.17 m
    moved = np.diff(result.signals["state"].col("p_WE_x")[[0, -1]])[0]
    assert ideal < -0.15 and 0.4 * ideal > moved > 1.5 * ideal, (moved, ideal)
    # measured: PAC 0.9 mm, the baseline 73 mm (its admittance lags the sensor chain)
    assert m["e_p_max_window"] < (0.005 if controller == "pac" else 0.15), m["e_p_max_window"]
    assert result.signals["impedance_state"].col("delta_dot_x")[-1] < 0.0


# Per shipped scenario: an override that makes a short run reach what the scenario is
# about (the force pulse, the wall), and a check that it did.
SMOKE = {
    "hover.yaml": ("{simulation: {duration: 0.5}}",
                   lambda m, s: m["tracking_error_max"] < 1e-3),
    "free_flight_pulse.yaml": (
        "{simulation: {duration: 0.6}, external_force: {start: 0.1, end: 0.6}}",
        lambda m, s: s["measured_force"].col("f_x")[-1] < -3.0
        and np.diff(s["state"].col("p_WE_x")[[0, -1]])[0] < -0.02),
    "robustness.yaml": (      # one drawn mismatch on top (apc run ignores the uncertainty)
        "{simulation: {duration: 0.6}, external_force: {start: 0.1, end: 0.6}, "
        "mismatch: {mass_scale: 1.08, com_offset: [0.01, 0.0, 0.0], thrust_scale: 0.96}}",
        lambda m, s: s["measured_force"].col("f_x")[-1] < -3.0
        and np.diff(s["state"].col("p_WE_x")[[0, -1]])[0] < -0.02),
    "robustness_wall.yaml": (  # a drawn wall and tip on top
        "{simulation: {duration: 2.0}, wall: {face_x: 0.455, tip_stiffness: 1.2e4, "
        "tip_relaxation_time: 0.008}, mismatch: {mass_scale: 0.93}}",
        lambda m, s: m["first_contact_time"] is not None and m["peak_force"] > 1.0),
    "torque_pulse.yaml": (    # the pulse from 0.1 s, perfect information: the body turns
        "{estimation: perfect, simulation: {duration: 0.6}, "
        "external_force: {start: 0.1, end: 0.6}}",
        lambda m, s: s["torque"].col("tau_x")[-2] == 0.1
        and s["rotational_impedance_state"].col("theta_x")[-1] > 5e-3     # 0.013 rad
        and m["e_rot_max_window"] < 5e-3),                                 # 3.3 mrad
    "wall_push.yaml": ("{simulation: {duration: 2.0}}",
                       lambda m, s: m["first_contact_time"] is not None
                       and m["peak_force"] > 1.0),
}


def test_every_shipped_scenario_has_a_smoke_run():
    assert sorted(SMOKE) == sorted(p.name for p in DIAGRAMS)


@pytest.mark.parametrize("path", DIAGRAMS, ids=[p.name for p in DIAGRAMS])
def test_smoke_run_every_scenario(path):
    override, reached = SMOKE[path.name]
    scenario = load_scenario(path, overrides=[override])
    result = run(scenario, progress=False, plots=False)
    assert result.metrics["sim_time"] == pytest.approx(scenario.simulation.duration)
    assert not result.metrics["crashed"]
    assert np.all(np.isfinite(result.signals["state"].data))
    assert reached(result.metrics, result.signals), result.metrics


def test_pac_holds_hover():
    """From 71 mm off the hover point, PAC brings the tool back (time constant about 1 s,
    set by the equal position and velocity weights) and holds it: a controller that does
    nothing keeps the offset."""
    scenario = load_scenario(overrides=[
        "{controller: pac, simulation: {duration: 3.0, initial_position: [0.05, -0.03, 1.04]},"
        " reference: {waypoints: [[0.0, 0.4, 0.0, 1.0]]}}"])
    result = run(scenario, progress=False, plots=False)
    st, ref = result.signals["state"], result.signals["reference"]
    err = np.linalg.norm(st.data[:, 0:3] - ref.data[:len(st.t), REF.p], axis=1)
    e0 = err[0]
    assert e0 == pytest.approx(np.linalg.norm([0.05, -0.03, 0.04]))
    at = lambda t: err[np.searchsorted(st.t, t)]                  # noqa: E731
    assert at(1.5) < 0.4 * e0 and err[-1] < 0.12 * e0, (at(1.5), err[-1])   # 0.29, 0.077
    assert np.all(np.diff(err[::10]) < 1e-4)                      # no overshoot, no wobble
    assert result.metrics["qp_failures"] == 0


def test_free_flight_pac_follows_ideal_impedance_better_than_sota():
    """A 1.5 s pulse at mbar = m, zeta = 0.5: PAC's e_p is well below the baseline's."""
    base = DIAGRAMS[0].parent / "free_flight_pulse.yaml"
    errors = {}
    for controller in ("pac", "sota"):
        scenario = load_scenario(base, overrides=[
            f"{{controller: {controller}, simulation: {{duration: 2.0}}, "
            "external_force: {start: 0.5, end: 2.0}, "
            "impedance: {mass: [], damping: [], stiffness: [], apparent_mass: 2.8, "
            "natural_frequency: 2.0, damping_ratio: 0.5}}"])
        errors[controller] = run(scenario, progress=False).metrics["e_p_rms"]
    assert errors["pac"] < 0.3 * errors["sota"], errors


def test_diagram_renders_with_named_blocks():
    """The named blocks are nodes of the rendered diagram: each node's label carries
    ``name=<system name>`` on a line of its own, so a port called ``reference`` (the
    controller's input, the source's output) or a logger ``log_reference`` does not
    count as the block."""
    import re

    scenario = load_scenario(DIAGRAMS[0].parent / "free_flight_pulse.yaml")
    diagram = build_closed_loop(scenario).diagram
    dot = diagram.GetGraphvizString(max_depth=1)
    nodes = re.findall(r"^name=([^\s<]+)$", dot, flags=re.MULTILINE)
    assert nodes[0] == diagram.get_name()                  # the diagram, then its blocks
    blocks = set(nodes[1:])
    assert blocks == {s.get_name() for s in diagram.GetSystems()}
    for block in ("controller", "station", "reference", "ideal_impedance", "external_force"):
        assert block in blocks, (block, sorted(blocks))


def test_pac_impedance_state_is_aligned_with_the_ideal_impedance():
    """With perfect information PAC's own chi (logged from its impedance_state port) is
    the ideal impedance of the true force, up to the held-force discretization: no
    one-period lag (which showed as a 0.3 mm offset)."""
    scenario = load_scenario(DIAGRAMS[0].parent / "free_flight_pulse.yaml", overrides=[
        "{estimation: perfect, simulation: {duration: 2.0}, "
        "external_force: {start: 0.5, end: 2.0}}"])
    result = run(scenario, progress=False, plots=False)
    imp, ideal = result.signals["impedance_state"], result.signals["ideal_impedance"]
    own = np.interp(ideal.t, imp.t, imp.col("delta_x"))
    gap = np.max(np.abs(own - ideal.col("delta_x")))
    assert gap < 2e-5, gap
    lagged = np.interp(ideal.t - 0.004, imp.t, imp.col("delta_x"))
    assert np.max(np.abs(lagged - ideal.col("delta_x"))) > 5 * gap   # the test can see a lag
    m = result.metrics
    assert abs(m["e_p_own_rms_window"] - m["e_p_rms_window"]) < 2e-5


def test_one_controller_list():
    """The controller blocks are the feedback controllers the config and the studies
    name (one list, apc_drake.config.FEEDBACK_CONTROLLERS)."""
    from apc_drake.config import CONTROLLERS, FEEDBACK_CONTROLLERS
    from apc_drake.control.blocks import CONTROLLER_FACTORIES
    from apc_drake.studies import grid, montecarlo, sweep

    assert tuple(CONTROLLER_FACTORIES) == FEEDBACK_CONTROLLERS
    assert CONTROLLERS == ("none",) + FEEDBACK_CONTROLLERS
    assert grid.CONTROLLERS is montecarlo.CONTROLLERS is sweep.CONTROLLERS is FEEDBACK_CONTROLLERS

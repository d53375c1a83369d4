"""Wall contact sanity: static push, FT reading against contact results, no early contact,
crash detection, reports and the Meshcat recording."""

import json

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from apc_drake.analysis.report import write_report
from apc_drake.config import GRAVITY, load_scenario
from apc_drake.hexarotor.allocation import allocation_matrices, hover_thrusts
from apc_drake.hexarotor.plant import add_hexarotor_plant
from apc_drake.scenarios.contact import ToolContactForce
from apc_drake.scenarios.run import run
import browser
from conftest import ROOT

WALL = ROOT / "diagrams" / "wall_push.yaml"


def _static_push(push_force: float, gap: float = 0.002, duration: float = 3.0,
                 contact_model: str = "point"):
    """Open-loop rotors set to hover + push_force along +x_W; the tip starts ``gap`` from
    the wall.  Returns (times, tip x, contact force on the tool, FT wrench)."""
    scenario = load_scenario(WALL, overrides=[
        "{simulation: {initial_position: [%r, 0.0, 1.0]}}" % (0.45 - 0.4 - gap),
        "{simulation: {plant: {contact_model: %s}}}" % contact_model])
    G_f, G_tau = allocation_matrices(scenario.robot)
    gamma = hover_thrusts(scenario.robot) + np.linalg.solve(
        np.vstack([G_f, G_tau]), [push_force, 0, 0, 0, 0, 0])
    builder = DiagramBuilder()
    sim = scenario.simulation
    hx = add_hexarotor_plant(builder, scenario.robot, sim.plant, scenario.wall,
                             sim.initial_position, sim.initial_yaw_deg, initial_thrust=gamma)
    contact = builder.AddSystem(ToolContactForce(
        hx.tool_tip.index(), hx.plant.GetCollisionGeometriesForBody(hx.tool_tip)))
    builder.Connect(hx.plant.get_contact_results_output_port(), contact.get_input_port(0))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    ctx = simulator.get_mutable_context()
    hx.actuators.get_input_port().FixValue(hx.actuators.GetMyContextFromRoot(ctx), np.zeros(6))
    hx.applier.GetInputPort("force").FixValue(hx.applier.GetMyContextFromRoot(ctx),
                                               np.zeros(3))
    contact.get_input_port(1).FixValue(contact.GetMyContextFromRoot(ctx), np.zeros(3))
    rows = []
    for t in np.arange(0.0, duration, 0.005):
        simulator.AdvanceTo(t)
        pc = hx.plant.GetMyContextFromRoot(ctx)
        p_tip = hx.plant.EvalBodyPoseInWorld(pc, hx.tool_tip).translation()
        f = contact.get_output_port().Eval(contact.GetMyContextFromRoot(ctx))
        ft = hx.ft_wrench.get_output_port().Eval(hx.ft_wrench.GetMyContextFromRoot(ctx))
        rows.append(np.r_[t, p_tip[0], f, ft])
    return np.array(rows), scenario


def test_hydroelastic_tip_pushes_as_its_pressure_field_says():
    """The tip as a compliant hydroelastic sphere (modulus E, radius R) on the rigid
    wall: the tool force read from the hydroelastic contact surfaces balances the push,
    the FT joint agrees, and the penetration is the one of Drake's pressure field
    p = E (1 - r/R) integrated over the contact disk by hand,
    F(d) = E (pi a^2 - 2 pi (R^3 - (R - d)^3) / (3 R)), a^2 = R^2 - (R - d)^2."""
    from scipy.optimize import brentq

    E, R = 5.0e6, 0.015                              # models/hexarotor.sdf

    def force(d):
        h = R - d
        return E * (np.pi * (R**2 - h**2) - 2 * np.pi * (R**3 - h**3) / (3 * R))

    depth = {}
    for push in (1.0, 5.0):
        rows, scenario = _static_push(push, contact_model="hydroelastic_with_fallback")
        t, x_tip, f, ft = rows[:, 0], rows[:, 1], rows[:, 2:5], rows[:, 5:11]
        steady = t > 2.0
        np.testing.assert_allclose(-f[steady, 0], push, atol=0.02)
        m_tip = scenario.sensors.ft.tool_mass
        np.testing.assert_allclose(ft[steady, 3:], -f[steady] + [0, 0, m_tip * GRAVITY],
                                   atol=0.05)
        depth[push] = np.mean(x_tip[steady]) - 0.45
    expected = {p: brentq(lambda d: force(d) - p, 1e-9, R) for p in depth}
    # the field lives on a tessellated sphere (mesh_resolution_hint 3 mm) whose faces lie
    # about 0.1 mm inside the true sphere: that offsets both depths alike, so compare
    # how much deeper 5 N pushes than 1 N (measured 0.311 against 0.312 mm)
    assert depth[5.0] - depth[1.0] == pytest.approx(expected[5.0] - expected[1.0], rel=0.05)
    assert 0.0 < depth[1.0] - expected[1.0] < 0.2e-3


def test_static_push_gives_the_pushed_force():
    rows, scenario = _static_push(3.0)
    t, x_tip, f, ft = rows[:, 0], rows[:, 1], rows[:, 2:5], rows[:, 5:11]
    steady = t > 2.0
    np.testing.assert_allclose(-f[steady, 0], 3.0, atol=0.02)
    np.testing.assert_allclose(f[steady, 1:], 0.0, atol=0.02)
    # no contact before the tip reaches the wall face
    before = x_tip < 0.45 - 1e-4
    assert np.any(before)
    np.testing.assert_array_equal(f[before], 0.0)
    # the FT joint reads the force of the body on the tip: minus the contact force plus
    # the tip's weight (E is aligned with W here up to the small settled pitch)
    m_tip = scenario.sensors.ft.tool_mass
    np.testing.assert_allclose(ft[steady, 3:], -f[steady] + [0, 0, m_tip * GRAVITY], atol=0.05)


def test_wall_scenario_metrics_and_report(tmp_path):
    scenario = load_scenario(WALL, overrides=["{simulation: {duration: 5.0}}"])
    result = run(scenario, out_dir=tmp_path / "wall", progress=False)
    m = result.metrics
    assert not m["crashed"], m["crash_reason"]
    assert m["first_contact_time"] is not None and 1.0 < m["first_contact_time"] < 2.5
    for key in ("contact_losses", "contact_loss_duration", "peak_force", "max_pitch_deg",
                "steady_windows", "thrust_saturated_fraction", "rate_saturated_fraction",
                "any_limit_fraction"):
        assert key in m
    (window,) = m["steady_windows"]
    assert window["start"] == pytest.approx(3.0)
    assert window["normal_force_mean"] > 1.0
    # the second window (the deeper push, from 14 s) is beyond this run: said, not 0 N
    assert m["steady_windows_cut"] == [[14.0, None]]
    assert any("steady window(s) from 14 s" in w for w in m["warnings"]), m["warnings"]
    # the FT chain (estimation: ukf in wall_push.yaml) against the contact results: in
    # steady contact the hard deadband passes the force unbiased, within noise and lag
    assert scenario.sensors.ft.deadband_mode == "hard"
    true_f, measured = result.signals["force"], result.signals["measured_force"]
    sel = true_f.t >= 4.0        # the last second: the bounces of first contact are over
    gap = measured.data[sel, 0] - true_f.data[sel, 0]
    assert np.mean(gap) == pytest.approx(0.0, abs=0.05)
    assert np.max(np.abs(gap - np.mean(gap))) < 0.3
    for name in ("fig8_wall.png", "fig9_prediction.png", "run.png"):
        assert (tmp_path / "wall" / name).is_file()
    report = write_report(tmp_path / "wall").read_text()
    assert "first_contact_time" in report and "fig8_wall.png" in report
    assert "```yaml" in report
    assert json.loads((tmp_path / "wall" / "metrics.json").read_text())["crashed"] is False
    # apc compare: the same run twice side by side, then a folder that is not a run
    from apc_drake.analysis.report import compare_report
    from apc_drake.config import ConfigError

    page = compare_report([tmp_path / "wall", tmp_path / "wall"], tmp_path / "cmp").read_text()
    assert (tmp_path / "cmp" / "fig8_side_by_side.png").is_file()
    assert (tmp_path / "cmp" / "fig9_side_by_side.png").is_file()
    std = f"{window['normal_force_std']:.4f}"
    assert page.count(std) == 2 and "| std / first run's, 3.0-5.0 s | 1.00 | 1.00 |" in page
    assert f"| contact losses after first contact | {m['contact_losses']} |" in page
    with pytest.raises(ConfigError, match="not a run folder"):
        compare_report([tmp_path / "cmp"], tmp_path / "cmp2")


def test_airframe_touching_the_wall_ends_the_run():
    # the tool points along +y (yaw 90 deg) and PAC flies the body sideways at the wall:
    # the hub (reaching 0.15 m along x) hits the face at x = 0.45 first
    scenario = load_scenario(WALL, overrides=[
        "{wall: {face_x: 0.45}, simulation: {duration: 2.0, initial_yaw_deg: 90.0}, "
        "reference: {yaw_deg: 90.0, waypoints: [[0.0, 0.0, 0.4, 1.0], [1.0, 0.6, 0.4, 1.0]]}}"])
    result = run(scenario, progress=False, plots=False)
    assert result.metrics["crashed"]
    assert "wall" in result.metrics["crash_reason"]
    assert 0.3 < result.metrics["sim_time"] < 1.5, result.metrics["sim_time"]


def test_a_robot_that_starts_in_the_wall_is_refused():
    from apc_drake.config import ConfigError
    from apc_drake.scenarios.run import check_scenario

    scenario = load_scenario(WALL, overrides=[
        "{wall: {face_x: 0.1}, simulation: {initial_position: [-0.045, 0.0, 1.0]}}"])
    with pytest.raises(ConfigError, match="wall.face_x: the robot starts in or against"):
        check_scenario(scenario)


@pytest.mark.skipif(browser.CHROMIUM is None, reason="Chromium is not installed (Debian package "
                                             "'chromium'; .ci/run installs it)")
def test_meshcat_recording_renders_in_headless_chromium(tmp_path):
    html = tmp_path / "wall.html"
    scenario = load_scenario(WALL, overrides=["{simulation: {duration: 0.3}}"])
    run(scenario, progress=False, plots=False, record=html)
    text = html.read_text()
    assert "<html" in text.lower() and len(text) > 10_000
    shot = tmp_path / "shot.png"
    meshes = browser.screenshot(html.as_uri(), shot, size=(800, 600), timeout=90)
    # the robot and the wall are drawn: the picture differs from Meshcat's empty scene
    # (rendered the same way) over much of its area; the wall alone covers about a fifth
    from pydrake.geometry import Meshcat

    empty_html = tmp_path / "empty.html"
    empty_html.write_text(Meshcat().StaticHtml())
    empty = tmp_path / "empty.png"
    browser.screenshot(empty_html.as_uri(), empty, ready_js=browser.VIEWER_READY,
                       size=(800, 600), timeout=90)
    assert meshes >= 10
    assert browser.changed_fraction(shot, empty) > 0.05


def _pair_properties(hx):
    """(k, tau) of the tool-tip / wall pair as Drake combines them (stiffness in series,
    SAP relaxation times summed), read from the models' proximity properties."""
    inspector = hx.scene_graph.model_inspector()
    values = {}
    for body_name in ("tool_tip", "wall"):
        body = hx.plant.GetBodyByName(body_name)
        (gid,) = hx.plant.GetCollisionGeometriesForBody(body)
        props = inspector.GetProximityProperties(gid)
        values[body_name] = (props.GetProperty("material", "point_contact_stiffness"),
                             props.GetProperty("material", "relaxation_time"))
    (k1, t1), (k2, t2) = values["tool_tip"], values["wall"]
    return k1 * k2 / (k1 + k2), t1 + t2


@pytest.mark.parametrize("tip", [{}, {"tip_stiffness": 5.0e3, "tip_relaxation_time": 0.02}],
                         ids=["model tip", "soft, dissipative tip"])
def test_tool_hits_the_wall_as_a_spring_damper_says(tip):
    """The robot, rotors at hover thrust, flies its tool into the wall at 0.2 m/s: its
    restitution and contact duration are those of a spring-damper that cannot pull (the
    pair's k, c = k tau as Drake combines the models' properties) on the robot's 2.8 kg;
    with the model's tip and with one set by ``wall.tip_stiffness`` and
    ``wall.tip_relaxation_time``."""
    from pydrake.multibody.math import SpatialVelocity

    v0, gap = 0.2, 0.01
    scenario = load_scenario(WALL, overrides=[
        "{simulation: {initial_position: [%r, 0.0, 1.0]}}" % (0.45 - 0.4 - gap),
        "{wall: %s}" % (tip or {})])
    builder = DiagramBuilder()
    sim = scenario.simulation
    hx = add_hexarotor_plant(builder, scenario.robot, sim.plant, scenario.wall,
                             sim.initial_position, sim.initial_yaw_deg)
    contact = builder.AddSystem(ToolContactForce(hx.tool_tip.index()))
    builder.Connect(hx.plant.get_contact_results_output_port(), contact.get_input_port(0))
    simulator = Simulator(builder.Build())
    ctx = simulator.get_mutable_context()
    hx.actuators.get_input_port().FixValue(hx.actuators.GetMyContextFromRoot(ctx), np.zeros(6))
    hx.applier.GetInputPort("force").FixValue(hx.applier.GetMyContextFromRoot(ctx),
                                               np.zeros(3))
    contact.get_input_port(1).FixValue(contact.GetMyContextFromRoot(ctx), np.zeros(3))
    pc = hx.plant.GetMyMutableContextFromRoot(ctx)
    hx.plant.SetFreeBodySpatialVelocity(pc, hx.body, SpatialVelocity([0, 0, 0], [v0, 0, 0]))
    rows = []
    for t in np.arange(0.0, 0.2, 0.0005):
        simulator.AdvanceTo(t)
        v = hx.plant.EvalBodySpatialVelocityInWorld(pc, hx.body).translational()[0]
        f = contact.get_output_port().Eval(contact.GetMyContextFromRoot(ctx))[0]
        rows.append((t, v, f))
    t, v, f = np.array(rows).T
    touching = np.abs(f) > 1e-6
    first = np.argmax(touching)
    last = first + np.argmax(~touching[first:])
    duration = t[last] - t[first]
    e = -v[last + 5] / v0
    k, tau = _pair_properties(hx)
    if tip:       # the configured tip in series with the 1e6 N/m, 2 ms wall
        assert k == pytest.approx(5e3 * 1e6 / (5e3 + 1e6)) and tau == pytest.approx(0.022)
    # the continuous spring-damper with the same k and tau: SAP at 1 ms dissipates a
    # little more, the duration agrees (measured: e 0.57 against 0.62)
    e_ref, duration_ref = _spring_damper_impact(k, k * tau, 2.8, v0)
    assert 0.0 < e < e_ref < e + 0.1, (e, e_ref)
    assert duration == pytest.approx(duration_ref, rel=0.15), (duration, duration_ref)
    assert v[last + 5] < 0 and v[-1] < 0                       # it bounced off once


def _spring_damper_impact(k, c, m, v0):
    """Restitution and contact duration of a mass ``m`` hitting a spring-damper that
    cannot pull (force max(0, k d + c d')), integrated by scipy (a hand-written model
    of the contact, independent of Drake)."""
    from scipy.integrate import solve_ivp

    def rhs(t, y):
        d, dv = y
        return [dv, -max(0.0, k * d + c * dv) / m if d > 0 else 0.0]

    def released(t, y):
        return k * y[0] + c * y[1] if t > 1e-4 else 1.0

    released.terminal, released.direction = True, -1
    r = solve_ivp(rhs, [0.0, 0.2], [0.0, v0], events=released, max_step=1e-5, rtol=1e-9,
                  atol=1e-12)
    return -r.y[1, -1] / v0, r.t[-1]


@pytest.mark.slow
def test_shipped_wall_push_baseline_rings_and_pac_holds(tmp_path):
    """The README's wall table in brief, on the shipped scenario (base impedance, rotor
    lag, control and FT latency): both hold contact and the designed mean force in both
    steady windows, neither crashes, and the baseline's steady force deviates at least 3
    times more than PAC's (measured: 6.2 and 11.0 times)."""
    results = {}
    for controller in ("pac", "sota"):
        scenario = load_scenario(WALL, overrides=[f"controller: {controller}"])
        results[controller] = run(scenario, progress=False, plots=False).metrics
    for controller, m in results.items():
        assert not m["crashed"], (controller, m["crash_reason"])
        w1, w2 = m["steady_windows"]
        assert w1["normal_force_mean"] == pytest.approx(11.2 * 0.12, abs=0.05)
        assert w2["normal_force_mean"] == pytest.approx(11.2 * 0.20, abs=0.05)
    pac, sota = results["pac"]["steady_windows"], results["sota"]["steady_windows"]
    for p, s in zip(pac, sota):
        assert p["normal_force_std"] < 0.1
        assert s["normal_force_std"] > 3 * p["normal_force_std"]
    assert results["sota"]["contact_losses"] > results["pac"]["contact_losses"]


@pytest.mark.parametrize("tilt", [0.0, 10.0, -7.5])
def test_a_tilted_wall_is_where_its_fields_say(tilt):
    """The welded wall's face, queried through SceneGraph's signed distance, is the plane
    through [face_x, 0, tilt_height] with normal wall_normal(): points in front of it and
    behind it at several heights."""
    from pydrake.geometry import QueryObject
    from apc_drake.config import RobotConfig, WallConfig, wall_face_x, wall_normal
    from pydrake.multibody.plant import MultibodyPlantConfig

    wall = WallConfig(enabled=True, face_x=0.5, tilt_deg=tilt, tilt_height=1.0)
    builder = DiagramBuilder()
    hx = add_hexarotor_plant(builder, RobotConfig(), MultibodyPlantConfig(time_step=0.001),
                             wall, initial_position=(-1.0, 0.0, 1.0))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    sg_context = hx.scene_graph.GetMyContextFromRoot(context)
    query = hx.scene_graph.get_query_output_port().Eval(sg_context)
    inspector = query.inspector()
    wall_ids = [g for g in inspector.GetAllGeometryIds()
                if "wall" in inspector.GetName(g) and inspector.GetProximityProperties(g)]
    n_in = wall_normal(wall)
    for z in (0.6, 1.0, 1.4):
        for gap in (-0.02, 0.03):                      # in front of it, and inside
            p = np.array([wall_face_x(wall, z), 0.0, z]) - gap * n_in
            d = [r.distance for r in query.ComputeSignedDistanceToPoint(p, 1.0)
                 if r.id_G in wall_ids]
            assert d and d[0] == pytest.approx(gap, abs=1e-9), (z, gap, d)


@pytest.mark.parametrize("t_end, expected", [
    (3.0, []), (3.5, []), (4.0, [(3.0, 4.0)]), (12.5, [(3.0, 12.0)]),
    (22.0, [(3.0, 12.0), (14.0, 22.0)])])
def test_steady_windows_cut_by_the_end_of_a_run(t_end, expected):
    """A window the end of a shortened run cuts below MIN_STEADY_WINDOW is not measured
    (a window of one sample once reported a steady force std of 0 N)."""
    from apc_drake.analysis.metrics import MIN_STEADY_WINDOW, steady_windows
    assert MIN_STEADY_WINDOW == 1.0
    assert steady_windows(load_scenario(WALL), t_end) == expected

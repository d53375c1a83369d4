"""Diagram-level contracts of the station and the controller blocks: ports, two
controllers on one station, a controller without a Scenario, randomness in the Context,
reset-and-rerun."""

import numpy as np
import pytest
from pydrake.common import RandomGenerator
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput

from apc_drake.config import ImpedanceConfig, NmpcConfig, RobotConfig, load_scenario
from apc_drake.control.blocks import (TIMING_FIELDS, make_controller, make_pac_controller,
                                      nmpc_systems)
from apc_drake.hexarotor.allocation import RobotModel
from apc_drake.hexarotor.tool import initial_tool_position
from apc_drake.nmpc.ocp import hover_reference
from apc_drake.scenarios.build import build_closed_loop, reference_source
from apc_drake.scenarios.run import run, warm_up
from apc_drake.scenarios.sources import make_force_source
from apc_drake.scenarios.station import STATION_OUTPUTS, make_hexarotor_station
from conftest import ROOT

FREE_FLIGHT = ROOT / "diagrams" / "free_flight_pulse.yaml"


def _scenario(*extra):
    return load_scenario(FREE_FLIGHT, overrides=[
        "{simulation: {duration: 1.0}, external_force: {start: 0.2, end: 1.0}}", *extra])


@pytest.mark.parametrize("estimation", ["ukf", "perfect"])
def test_station_ports(estimation):
    station = make_hexarotor_station(_scenario(f"estimation: {estimation}"))
    inputs = [station.get_input_port(i).get_name() for i in range(station.num_input_ports())]
    outputs = {station.get_output_port(i).get_name(): station.get_output_port(i)
               for i in range(station.num_output_ports())}
    assert inputs == ["thrust_rate_command", "external_force", "external_torque"]
    for name, size in zip(STATION_OUTPUTS, (13, 3, 13, 3, 6, 3, 3), strict=True):
        assert outputs[name].size() == size
    assert ("ukf" in [s.get_name() for s in station.GetSystems()]) == (estimation == "ukf")


def test_pac_drives_and_sota_shadows_on_one_station():
    """Two controllers on one station: PAC's commands drive the rotors, SoTA reads the
    same inputs and its commands are only logged."""
    warm_up()
    scenario = _scenario()
    builder = DiagramBuilder()
    station = builder.AddNamedSystem("station", make_hexarotor_station(scenario))
    force = builder.AddSystem(make_force_source(scenario.external_force))
    builder.Connect(force.get_output_port(), station.GetInputPort("external_force"))
    reference = builder.AddSystem(reference_source(scenario))
    logs = {}
    for kind in ("pac", "sota"):
        c = builder.AddNamedSystem(kind, make_controller(kind, scenario.robot, scenario.nmpc,
                                                         scenario.impedance))
        for src, dst in (("estimated_state", "estimated_state"), ("thrust", "thrust"),
                         ("measured_force", "contact_force")):
            builder.Connect(station.GetOutputPort(src), c.GetInputPort(dst))
        builder.Connect(reference.get_output_port(), c.GetInputPort("reference"))
        logs[kind] = LogVectorOutput(c.GetOutputPort("thrust_rate_command"), builder, 0.004)
        logs[kind + "_status"] = LogVectorOutput(c.GetOutputPort("solver_status"), builder,
                                                 0.004)
        if kind == "pac":
            builder.Connect(c.GetOutputPort("thrust_rate_command"),
                            station.GetInputPort("thrust_rate_command"))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    diagram.SetRandomContext(simulator.get_mutable_context(), RandomGenerator(3))
    simulator.AdvanceTo(1.0)
    ctx = simulator.get_context()
    pac = logs["pac"].FindLog(ctx).data()
    sota = logs["sota"].FindLog(ctx).data()
    assert pac.shape == sota.shape and pac.shape[1] > 200
    assert np.all(np.isfinite(pac)) and np.all(np.isfinite(sota))
    after = logs["pac"].FindLog(ctx).sample_times() > 0.25     # the force acts from 0.2 s
    # both respond to the force; they are different controllers
    assert np.max(np.abs(pac[:, after])) > 0.5 and np.max(np.abs(sota[:, after])) > 0.5
    assert np.max(np.abs(pac - sota)) > 0.1
    for kind in ("pac", "sota"):
        status = logs[kind + "_status"].FindLog(ctx).data()
        assert np.all(status[3] == 0) and np.all(status[4] == 0)   # no failure, no inaccuracy


def test_controller_block_without_a_scenario():
    """PAC built from its own config sections only, used as a plain Drake system."""
    warm_up()
    robot, nmpc = RobotConfig(), NmpcConfig()
    pac = make_pac_controller(robot, nmpc, ImpedanceConfig())
    simulator = Simulator(pac)
    ctx = simulator.get_mutable_context()
    p_hover = initial_tool_position([0.0, 0.0, 1.0], 0.0, robot.tool_offset)
    state = np.r_[p_hover + [0.05, 0.0, 0.0], np.zeros(3), 1.0, 0.0, 0.0, 0.0, np.zeros(3)]
    pac.GetInputPort("estimated_state").FixValue(ctx, state)
    pac.GetInputPort("thrust").FixValue(ctx, RobotModel.from_config(robot).hover_thrust)
    pac.GetInputPort("contact_force").FixValue(ctx, np.zeros(3))
    pac.GetInputPort("reference").FixValue(ctx, hover_reference(
        p_hover, nmpc.num_intervals + 1).ravel())
    simulator.AdvanceTo(0.01)      # updates at 0, 4 and 8 ms
    u = pac.GetOutputPort("thrust_rate_command").Eval(ctx)
    assert np.linalg.norm(u) > 0.1          # 5 cm off the reference: it acts
    memory = pac.memory(ctx)
    assert memory.steps == 3 and memory.failures == 0
    assert pac.timing_log().shape == (3, len(TIMING_FIELDS))


def _signals(result, names):
    return {n: result.signals[n].data.copy() for n in names}


def test_same_seed_reproduces_a_run_bit_for_bit_and_another_seed_changes_the_noise():
    names = ("estimated_state", "measured_force", "command", "state", "imu_bias")
    runs = [run(_scenario(f"random_seed: {seed}", "{simulation: {duration: 0.4}}"),
                progress=False, plots=False) for seed in (11, 11, 12)]
    a, b, c = (_signals(r, names) for r in runs)
    for n in names:
        np.testing.assert_array_equal(a[n], b[n], err_msg=n)
    assert not np.array_equal(a["imu_bias"], c["imu_bias"])
    assert not np.array_equal(a["estimated_state"], c["estimated_state"])
    # the noise is random state: one diagram, two seeds, no rebuild
    loop = build_closed_loop(_scenario())
    ctx = loop.diagram.CreateDefaultContext()
    bias = loop.station.GetSubsystemByName("imu").GetSubsystemByName("bias")  # before sampling
    bias_ctx = bias.GetMyContextFromRoot(ctx)
    loop.diagram.SetRandomContext(ctx, RandomGenerator(1))
    first = bias.get_output_port().Eval(bias_ctx).copy()
    assert np.all(first != 0.0)
    loop.diagram.SetRandomContext(ctx, RandomGenerator(2))
    assert not np.array_equal(first, bias.get_output_port().Eval(bias_ctx))


def test_reset_and_rerun_of_a_context_gives_identical_commands():
    warm_up()
    loop = build_closed_loop(_scenario())
    simulator = Simulator(loop.diagram)
    ctx = simulator.get_mutable_context()
    default = loop.diagram.CreateDefaultContext()
    logger = loop.loggers["command"]
    commands = []
    for _ in range(2):
        ctx.SetTimeStateAndParametersFrom(default)
        loop.diagram.SetRandomContext(ctx, RandomGenerator(5))
        logger.FindMutableLog(ctx).Clear()
        simulator.Initialize()
        simulator.AdvanceTo(0.5)
        commands.append(logger.FindLog(ctx).data().copy())
    assert commands[0].shape[1] > 100
    np.testing.assert_array_equal(commands[0], commands[1])
    assert np.max(np.abs(commands[0])) > 0.1
    assert nmpc_systems(loop.controller)[0].memory(
        nmpc_systems(loop.controller)[0].GetMyContextFromRoot(ctx)).steps > 100


def test_waypoint_trajectory_is_a_smooth_quintic_blend():
    from apc_drake.scenarios.sources import WaypointTrajectory
    wps = [[1.0, 0.4, 0.0, 1.0], [2.0, 0.6, 0.1, 1.0], [5.0, 0.6, 0.1, 0.7]]
    traj = WaypointTrajectory(wps, [0.4, 0.0, 1.0])
    t = np.linspace(0.0, 6.0, 6001)
    p, v, a = traj.evaluate(t)
    np.testing.assert_allclose(p[t <= 1.0], [[0.4, 0.0, 1.0]] * np.sum(t <= 1.0))
    np.testing.assert_allclose(p[-1], [0.6, 0.1, 0.7])
    mid = traj.evaluate([1.5])
    np.testing.assert_allclose(mid[0][0], [0.5, 0.05, 1.0])
    np.testing.assert_allclose(mid[1][0], 1.875 * np.array([0.2, 0.1, 0.0]) / 1.0)
    # velocity and acceleration are the derivatives (finite differences) and continuous
    dt = t[1] - t[0]
    np.testing.assert_allclose(np.gradient(p, dt, axis=0)[1:-1], v[1:-1], atol=2e-4)
    np.testing.assert_allclose(np.gradient(v, dt, axis=0)[1:-1], a[1:-1], atol=5e-3)
    assert np.max(np.abs(np.diff(v, axis=0))) <= np.max(np.abs(a)) * dt * 1.01   # no jumps

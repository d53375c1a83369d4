"""The closed loop of a scenario: station + sources + controller + loggers.

::

  reference ──► controller (pac | sota | none) ──thrust_rate_command──► station
     ▲              ▲ estimated_state  ▲ contact_force  ▲ thrust          │ ▲ external_force
     │              └──────────────────┴─────────────────┴─────────────────┘ │
     │  external force (TrajectorySource) ──────────────────────────────────┘
  ideal_impedance (LinearSystem driven by the station's true_force) ──► logger
  (with impedance.rotational.enabled) ideal_rotational_impedance (LinearSystem driven by
  the station's true_torque) ──► logger; the external torque source feeds the station's
  external_torque, its measured_torque the controller's contact_torque

The station (:mod:`apc_drake.scenarios.station`) holds the plant, the sensors, the
estimator and the force path; the controller block reads its ``estimated_state`` and
``measured_force`` (the truth with ``estimation: perfect``), and with
``nmpc.force_model: environment`` the surface estimator's ``surface``
(:func:`uses_surface_estimator`).
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

from apc_drake.config import Scenario, uses_estimation
from apc_drake.control.blocks import make_admittance_filter, make_controller
from apc_drake.hexarotor.tool import initial_tool_position
from apc_drake.scenarios.sources import ReferenceSource, make_force_source, make_torque_source
from apc_drake.scenarios.station import make_hexarotor_station, station_plant

LOG_SIGNALS = ("state", "thrust", "force", "reference", "ideal_impedance",
               # with a controller
               "command", "impedance_state", "solver_status", "prediction",
               # with estimation: ukf
               "estimated_state", "body_estimate", "covariance", "estimate_time",
               "estimator_status", "plant_state", "imu_bias", "measured_force",
               # with surface_estimator.enabled or nmpc.force_model: environment
               "surface_estimate",
               # with impedance.rotational.enabled
               "torque", "measured_torque", "ideal_rotational_impedance",
               "rotational_impedance_state")


@dc.dataclass
class ClosedLoop:
    """The built diagram and handles to its parts and loggers."""

    diagram: object
    scenario: Scenario
    station: object
    plant: object
    controller: object | None
    reference: ReferenceSource
    loggers: dict


def uses_surface_estimator(scenario: Scenario) -> bool:
    """Whether the loop has the :class:`apc_drake.sensing.surface.SurfaceEstimator`:
    with ``surface_estimator.enabled``, and always with a controller whose prediction
    needs the surface (``nmpc.force_model: environment``), which then reads its
    ``surface`` output (the estimator is part of that controller's loop, so it is added
    whatever ``enabled`` says; its output is logged as ``surface_estimate``)."""
    return (scenario.surface_estimator.enabled
            or (scenario.controller != "none" and scenario.nmpc.force_model == "environment"))


def reference_source(scenario: Scenario) -> ReferenceSource:
    """The scenario's motion reference over the NMPC horizon (hold the initial tool-tip
    position when no waypoints are given)."""
    sim, n = scenario.simulation, scenario.nmpc
    hold = initial_tool_position(sim.initial_position, sim.initial_yaw_deg,
                                 scenario.robot.tool_offset)
    return ReferenceSource(scenario.reference, hold, n.num_intervals, n.interval)


def build_closed_loop(scenario: Scenario, prediction_log_period: float = 0.1,
                      meshcat=None, log_signals: bool = True) -> ClosedLoop:
    """Build the diagram of ``scenario``; loggers record the signals in :data:`LOG_SIGNALS`
    that the scenario has (none with ``log_signals=False``).  With a
    ``pydrake.geometry.Meshcat`` the station draws itself there
    (``ApplyVisualizationConfig``)."""
    builder = DiagramBuilder()
    loop = add_closed_loop(builder, scenario, prediction_log_period, meshcat, log_signals)
    diagram = builder.Build()
    diagram.set_name(f"closed_loop_{scenario.name}")
    return dc.replace(loop, diagram=diagram)


def add_closed_loop(builder: DiagramBuilder, scenario: Scenario,
                    prediction_log_period: float = 0.1, meshcat=None,
                    log_signals: bool = True) -> ClosedLoop:
    """Add the closed loop of ``scenario`` to ``builder`` (as :func:`build_closed_loop`
    does, without building), so a caller can add its own systems (a monitor, a second
    controller) before ``builder.Build()``.  The returned ``ClosedLoop`` has
    ``diagram=None``."""
    station = builder.AddNamedSystem("station", make_hexarotor_station(scenario, meshcat))
    force = builder.AddNamedSystem("external_force", make_force_source(scenario.external_force))
    builder.Connect(force.get_output_port(), station.GetInputPort("external_force"))
    reference = builder.AddNamedSystem("reference", reference_source(scenario))
    # exact zero-order-hold discretization at the plant step: the true force is
    # piecewise constant over plant steps, so this is the ideal impedance response
    ideal = builder.AddNamedSystem("ideal_impedance", make_admittance_filter(
        scenario.impedance, period=scenario.simulation.plant.time_step))
    builder.Connect(station.GetOutputPort("true_force"), ideal.get_input_port())
    torque = builder.AddNamedSystem("external_torque",
                                    make_torque_source(scenario.external_force))
    builder.Connect(torque.get_output_port(), station.GetInputPort("external_torque"))
    rotational = scenario.impedance.rotational.enabled
    if rotational:
        ideal_rot = builder.AddNamedSystem("ideal_rotational_impedance", make_admittance_filter(
            scenario.impedance, period=scenario.simulation.plant.time_step, rotational=True))
        builder.Connect(station.GetOutputPort("true_torque"), ideal_rot.get_input_port())

    loggers = {}
    period = 1.0 / scenario.nmpc.rate
    log_period = scenario.simulation.publish_period

    def log(name, port, period_s):
        if not log_signals:
            return
        logger = LogVectorOutput(port, builder, period_s)
        logger.set_name(f"log_{name}")
        loggers[name] = logger

    controller = None
    if scenario.controller == "none":
        zero = builder.AddNamedSystem("zero_command", ConstantVectorSource(np.zeros(6)))
        builder.Connect(zero.get_output_port(), station.GetInputPort("thrust_rate_command"))
    else:
        controller = builder.AddNamedSystem("controller", make_controller(
            scenario.controller, scenario.robot, scenario.nmpc, scenario.impedance))
        for station_port, controller_port in (("estimated_state", "estimated_state"),
                                              ("thrust", "thrust"),
                                              ("measured_force", "contact_force"),
                                              ("measured_torque", "contact_torque")):
            builder.Connect(station.GetOutputPort(station_port),
                            controller.GetInputPort(controller_port))
        builder.Connect(reference.get_output_port(), controller.GetInputPort("reference"))
        builder.Connect(controller.GetOutputPort("thrust_rate_command"),
                        station.GetInputPort("thrust_rate_command"))
        log("command", controller.GetOutputPort("thrust_rate_command"), period)
        log("impedance_state", controller.GetOutputPort("impedance_state"), period)
        log("solver_status", controller.GetOutputPort("solver_status"), period)
        log("prediction", controller.GetOutputPort("prediction"), prediction_log_period)
        if rotational:
            log("rotational_impedance_state",
                controller.GetOutputPort("rotational_impedance_state"), period)

    if uses_surface_estimator(scenario):
        from apc_drake.sensing.surface import make_surface_estimator

        surface = builder.AddNamedSystem("surface_estimator", make_surface_estimator(scenario))
        builder.Connect(station.GetOutputPort("estimated_state"),
                        surface.GetInputPort("estimated_state"))
        builder.Connect(station.GetOutputPort("measured_force"),
                        surface.GetInputPort("contact_force"))
        log("surface_estimate", surface.GetOutputPort("surface"), log_period)
        if controller is not None and controller.HasInputPort("surface"):
            builder.Connect(surface.GetOutputPort("surface"), controller.GetInputPort("surface"))

    log("state", station.GetOutputPort("true_state"), log_period)
    log("thrust", station.GetOutputPort("thrust"), log_period)
    log("force", station.GetOutputPort("true_force"), log_period)
    log("reference", reference.get_output_port(), log_period)
    log("ideal_impedance", ideal.get_output_port(), log_period)
    if rotational:
        log("torque", station.GetOutputPort("true_torque"), log_period)
        log("measured_torque", station.GetOutputPort("measured_torque"), log_period)
        log("ideal_rotational_impedance", ideal_rot.get_output_port(), log_period)
    if uses_estimation(scenario):
        for name in ("estimated_state", "body_estimate", "covariance", "estimate_time",
                     "estimator_status", "plant_state", "imu_bias"):
            log(name, station.GetOutputPort(name), log_period)
        log("measured_force", station.GetOutputPort("measured_force"), log_period)
    return ClosedLoop(None, scenario, station, station_plant(station), controller,
                      reference, loggers)

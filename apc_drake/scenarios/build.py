"""Assemble the closed loop of a scenario as one Drake Diagram.

::

  reference ──► controller (pac | sota | none) ──u──► rotor_actuators ──► propellers ──► plant
                   ▲ estimated_state  ▲ contact_force                                    │
                   └── true_state ◄───┴── tool_contact_force ◄── contact results ◄───────┤
  external force (TrajectorySource) ──► tool_force_applier ───────────────────────────────┘
  ideal_impedance (LinearSystem driven by the true force) ──► logger

``scenario.estimation == "perfect"`` feeds the controller the plant's true state and the
true force on the tool tip; ``"true"`` feeds it the UKF estimate (IMU 500 Hz + mocap
150 Hz) and the force/torque sensor's filtered reading (noise, weight compensation with
the estimated attitude, Butterworth, deadband).
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np
from pydrake.geometry import MeshcatVisualizer, MeshcatVisualizerParams
from pydrake.multibody.meshcat import ContactVisualizer, ContactVisualizerParams
from pydrake.math import RigidTransform
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import Accelerometer, Gyroscope
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

from apc_drake.config import Scenario, uses_estimation
from apc_drake.control.blocks import make_admittance_filter, make_controller
from apc_drake.hexarotor.plant import add_hexarotor_plant, plant_state_to_model_state
from apc_drake.hexarotor.model import X
from apc_drake.scenarios.contact import ToolContactForce
from apc_drake.sensing.blocks import (Deadband, FtSensorModel, ImuModel, MocapModel,
                                      UkfEstimator, make_butterworth)
from apc_drake.scenarios.sources import ReferenceSource, TrueState, make_force_source

LOG_SIGNALS = ("state", "thrust", "force", "reference", "ideal_impedance",
               # with a controller
               "command", "impedance_state", "solver_status", "prediction",
               # with estimation: true
               "estimated_state", "body_estimate", "covariance", "estimate_time",
               "estimator_status", "plant_state", "imu_bias", "measured_force")


def _add_estimation(builder, scenario: Scenario, hx, log):
    """IMU (Drake Gyroscope + Accelerometer + noise), mocap, UKF and the FT chain
    (noise, weight compensation, Butterworth LinearSystem, deadband).  Returns the
    (estimated_state, contact_force) output ports the controller reads."""
    plant, body = hx.plant, hx.body
    se = scenario.sensors
    gyro = builder.AddNamedSystem("gyroscope", Gyroscope(body, RigidTransform()))
    accel = builder.AddNamedSystem("accelerometer", Accelerometer(
        body, RigidTransform(), plant.gravity_field().gravity_vector()))
    for sensor in (gyro, accel):
        builder.Connect(plant.get_body_poses_output_port(), sensor.get_body_poses_input_port())
        builder.Connect(plant.get_body_spatial_velocities_output_port(),
                        sensor.get_body_velocities_input_port())
    builder.Connect(plant.get_body_spatial_accelerations_output_port(),
                    accel.get_body_accelerations_input_port())
    buffer = int(np.ceil(se.imu.rate / se.ukf.rate)) + 2
    imu = builder.AddNamedSystem("imu", ImuModel(se.imu, se.seed, buffer))
    builder.Connect(gyro.get_measurement_output_port(), imu.GetInputPort("gyro_ideal"))
    builder.Connect(accel.get_measurement_output_port(), imu.GetInputPort("accel_ideal"))
    mocap = builder.AddNamedSystem("mocap", MocapModel(se.mocap, se.seed))
    builder.Connect(plant.get_state_output_port(), mocap.get_input_port())
    sim = scenario.simulation
    yaw = np.deg2rad(sim.initial_yaw_deg)
    x0 = np.zeros(16)
    x0[0:3] = sim.initial_position
    x0[6:10] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    ukf = builder.AddNamedSystem("ukf", UkfEstimator(se.ukf, se.imu, se.mocap, scenario.robot,
                                                     x0, buffer))
    builder.Connect(imu.GetOutputPort("samples"), ukf.GetInputPort("imu_samples"))
    builder.Connect(mocap.get_output_port(), ukf.GetInputPort("mocap_sample"))
    ft = builder.AddNamedSystem("ft_sensor", FtSensorModel(se.ft, scenario.robot, se.seed))
    builder.Connect(hx.ft_wrench.get_output_port(), ft.GetInputPort("wrench"))
    builder.Connect(ukf.GetOutputPort("estimated_state"), ft.GetInputPort("estimated_state"))
    butter = builder.AddNamedSystem("ft_butterworth", make_butterworth(se.ft))
    builder.Connect(ft.GetOutputPort("force"), butter.get_input_port())
    deadband = builder.AddNamedSystem("ft_deadband", Deadband(se.ft.deadband, mode=se.ft.deadband_mode))
    builder.Connect(butter.get_output_port(), deadband.get_input_port())
    period = 1.0 / scenario.nmpc.rate
    log("estimated_state", ukf.GetOutputPort("estimated_state"), period)
    log("body_estimate", ukf.GetOutputPort("body_state"), period)
    log("covariance", ukf.GetOutputPort("covariance"), period)
    log("estimate_time", ukf.GetOutputPort("estimate_time"), period)
    log("estimator_status", ukf.GetOutputPort("estimator_status"), period)
    log("plant_state", plant.get_state_output_port(), period)
    log("imu_bias", imu.GetOutputPort("bias"), period)
    log("measured_force", deadband.get_output_port(), scenario.simulation.publish_period)
    return ukf.GetOutputPort("estimated_state"), deadband.get_output_port()


@dc.dataclass
class ClosedLoop:
    """The built diagram and handles to its parts and loggers."""

    diagram: object
    scenario: Scenario
    plant: object
    hexarotor: object
    controller: object | None
    reference: ReferenceSource
    loggers: dict


def initial_tool_position(scenario: Scenario) -> np.ndarray:
    """p_WE at the initial pose (level, at ``simulation.initial_yaw_deg``)."""
    sim = scenario.simulation
    yaw = np.deg2rad(sim.initial_yaw_deg)
    q = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    state = np.r_[q, sim.initial_position, np.zeros(6)]
    return plant_state_to_model_state(state, np.zeros(6), np.zeros(3), scenario.robot)[X.p]


def build_closed_loop(scenario: Scenario, prediction_log_period: float = 0.1,
                      meshcat=None) -> ClosedLoop:
    """Build the diagram of ``scenario``; loggers record the signals in :data:`LOG_SIGNALS`.

    With a ``pydrake.geometry.Meshcat``, the robot and the wall are drawn there
    (``MeshcatVisualizer``) with the contact forces as arrows (``ContactVisualizer``).
    """
    builder = DiagramBuilder()
    hx = add_hexarotor_plant(builder, scenario)
    plant = hx.plant
    nmpc = scenario.nmpc
    period = 1.0 / nmpc.rate
    log_period = scenario.simulation.publish_period

    force = builder.AddNamedSystem("external_force", make_force_source(scenario.external_force))
    builder.Connect(force.get_output_port(), hx.force_applier.get_input_port())
    true_state = builder.AddNamedSystem("true_state", TrueState(scenario.robot))
    builder.Connect(plant.get_state_output_port(), true_state.get_input_port())
    tool_force = builder.AddNamedSystem("tool_contact_force", ToolContactForce(hx.tool_tip.index()))
    builder.Connect(plant.get_contact_results_output_port(), tool_force.GetInputPort("contact_results"))
    builder.Connect(force.get_output_port(), tool_force.GetInputPort("external_force"))
    reference = builder.AddNamedSystem("reference", ReferenceSource(
        scenario.reference, initial_tool_position(scenario), nmpc.num_intervals, nmpc.interval))
    # exact zero-order-hold discretization at the plant step: the true force is
    # piecewise constant over plant steps, so this is the ideal impedance response
    ideal = builder.AddNamedSystem("ideal_impedance", make_admittance_filter(
        scenario, period=scenario.simulation.plant.time_step))
    builder.Connect(tool_force.get_output_port(), ideal.get_input_port())

    loggers = {}

    def log(name, port, period_s):
        logger = LogVectorOutput(port, builder, period_s)
        logger.set_name(f"log_{name}")
        loggers[name] = logger

    # what the controller reads: the true values, or the sensors' chain
    state_port = true_state.get_output_port()
    force_port = tool_force.get_output_port()
    if uses_estimation(scenario):
        state_port, force_port = _add_estimation(builder, scenario, hx, log)

    controller = None
    if scenario.controller == "none":
        zero = builder.AddNamedSystem("zero_command", ConstantVectorSource(np.zeros(6)))
        builder.Connect(zero.get_output_port(), hx.actuators.get_input_port())
    else:
        # with the estimator, the controller runs one plant step after it, so it reads the
        # estimate made for that control instant rather than the one of the last period
        offset = scenario.simulation.plant.time_step if uses_estimation(scenario) else 0.0
        controller = builder.AddNamedSystem("controller", make_controller(scenario,
                                                                          offset=offset))
        builder.Connect(state_port, controller.GetInputPort("estimated_state"))
        builder.Connect(hx.actuators.get_output_port(), controller.GetInputPort("thrust"))
        builder.Connect(force_port, controller.GetInputPort("contact_force"))
        builder.Connect(reference.get_output_port(), controller.GetInputPort("reference"))
        builder.Connect(controller.GetOutputPort("thrust_rate_command"),
                        hx.actuators.get_input_port())
        log("command", controller.GetOutputPort("thrust_rate_command"), period)
        log("impedance_state", controller.GetOutputPort("impedance_state"), period)
        log("solver_status", controller.GetOutputPort("solver_status"), period)
        log("prediction", controller.GetOutputPort("prediction"), prediction_log_period)

    log("state", true_state.get_output_port(), log_period)
    log("thrust", hx.actuators.get_output_port(), log_period)
    log("force", tool_force.get_output_port(), log_period)
    log("reference", reference.get_output_port(), log_period)
    log("ideal_impedance", ideal.get_output_port(), log_period)
    if meshcat is not None:
        MeshcatVisualizer.AddToBuilder(builder, hx.scene_graph, meshcat,
                                       MeshcatVisualizerParams(publish_period=1.0 / 30.0))
        ContactVisualizer.AddToBuilder(builder, plant, meshcat, ContactVisualizerParams(
            publish_period=1.0 / 30.0, newtons_per_meter=20.0, force_threshold=0.05))
    diagram = builder.Build()
    diagram.set_name(f"closed_loop_{scenario.name}")
    return ClosedLoop(diagram, scenario, plant, hx, controller, reference, loggers)

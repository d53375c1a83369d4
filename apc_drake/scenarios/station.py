"""The hexarotor station: plant, propellers, actuators, sensors, estimator and force path
as one Drake Diagram with named ports (as manipulation's ``MakeHardwareStation``); the
caller wires a controller to it.

.. pydrake_system::

    name: hexarotor_station
    input_ports:
    - thrust_rate_command
    - external_force
    - external_torque
    output_ports:
    - estimated_state
    - measured_force
    - true_state
    - true_force
    - thrust
    - measured_torque
    - true_torque
    - plant_state
    - contact_results
    - query_object
    - (with sensors) imu_measurement, imu_bias, mocap_sample, ft_wrench,
      filtered_wrench, estimator_status, body_estimate, covariance, estimate_time

Inputs: ``thrust_rate_command`` (6, N/s) to the rotor actuators; ``external_force`` (3,
N, on the tool tip at E, in W; zero when unconnected is not allowed: connect a source);
``external_torque`` (3, N m, on the tool tip about E, in E; unconnected: none).

Outputs: ``estimated_state`` (13, ``[p_WE, v_WE, q_WB, w_WB_B]``) and ``measured_force``
(3, N, W) are what a controller reads: with ``estimation: ukf`` the UKF estimate (IMU +
motion capture) and the force path's filtered FT reading; with ``estimation: perfect``
the station has no sensors and these two ports carry the truth.  ``true_state`` (13) is
the plant's state in the same terms, ``true_force`` (3) the total environment force on
the tool tip (contact plus ``external_force``; without the wall there is nothing to touch
and it is ``external_force`` itself), ``thrust`` (6, N) the rotor thrusts,
``plant_state`` the MultibodyPlant state, ``contact_results`` and ``query_object`` for
visualizers.  ``measured_torque`` and ``true_torque`` (3, N m, in E) are the torque
counterparts: the environment's torque on the tool tip about E (contact moments about E
plus ``external_torque``), through the force path's torque output with the sensors
(:class:`apc_drake.sensing.ft.ForcePath`), the truth with ``estimation: perfect``.  With
a ``meshcat``, Drake's ``ApplyVisualizationConfig`` (the scenario's ``visualization``)
draws the plant, the wall and the contact forces in it.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import PassThrough
from pydrake.visualization import ApplyVisualizationConfig

from apc_drake.config import Scenario, uses_estimation
from apc_drake.hexarotor.plant import add_hexarotor_plant, apply_mismatch
from apc_drake.hexarotor.tool import ESTIMATED_STATE_SIZE, plant_state_to_tool_state
from apc_drake.scenarios.contact import ToolContactForce
from apc_drake.sensing.estimator import UkfEstimator, initial_nominal_state
from apc_drake.sensing.ft import ForcePath, make_butterworth, make_ft_sensor
from apc_drake.sensing.imu import make_imu
from apc_drake.sensing.mocap import make_mocap

STATION_OUTPUTS = ("estimated_state", "measured_force", "true_state", "true_force", "thrust",
                   "measured_torque", "true_torque")
"""The outputs every station has, whatever its sensors."""


class ToolTorque(LeafSystem):
    """The environment's torque on the tool tip about E, in E.

    .. pydrake_system::

        name: ToolTorque
        input_ports:
        - contact_results
        - body_poses
        - external_torque
        output_ports:
        - torque

    The moments about E of the contact forces on the tip (point pairs at their contact
    points; hydroelastic surfaces with their moment at the centroid), expressed in E (the
    tip body's frame), plus ``external_torque`` (already in E).
    """

    def __init__(self, tool_body_index, tool_geometries=()):
        super().__init__()
        from pydrake.common.value import Value
        from pydrake.math import RigidTransform
        from pydrake.multibody.plant import ContactResults

        self._tool = tool_body_index
        self._geometries = frozenset(tool_geometries)
        self.DeclareAbstractInputPort("contact_results", Value(ContactResults()))
        self.DeclareAbstractInputPort("body_poses", Value([RigidTransform()]))
        self.DeclareVectorInputPort("external_torque", 3)
        self.DeclareVectorOutputPort("torque", 3, self._calc)

    def _calc(self, context, output):
        results = self.get_input_port(0).Eval(context)
        X_WE = self.get_input_port(1).Eval(context)[int(self._tool)]
        p_WE = X_WE.translation()
        m_W = np.zeros(3)
        for i in range(results.num_point_pair_contacts()):
            info = results.point_pair_contact_info(i)
            sign = (1.0 if info.bodyB_index() == self._tool
                    else -1.0 if info.bodyA_index() == self._tool else 0.0)
            if sign:
                m_W += sign * np.cross(info.contact_point() - p_WE, info.contact_force())
        for i in range(results.num_hydroelastic_contacts()):
            info = results.hydroelastic_contact_info(i)
            surface = info.contact_surface()
            sign = (1.0 if surface.id_M() in self._geometries
                    else -1.0 if surface.id_N() in self._geometries else 0.0)
            if sign:
                F = info.F_Ac_W()
                m_W += sign * (F.rotational() + np.cross(surface.centroid() - p_WE,
                                                         F.translational()))
        output.SetFromVector(X_WE.rotation().matrix().T @ m_W
                             + self.get_input_port(2).Eval(context))


class TrueState(LeafSystem):
    """The plant's state in the controllers' terms.

    .. pydrake_system::

        name: TrueState
        input_ports:
        - plant_state
        output_ports:
        - state

    ``state`` (13) = ``[p_WE, v_WE, q_WB, w_WB_B]`` from the free body's state and the
    tool offset ``o_BE`` (m, in B).
    """

    def __init__(self, o_BE):
        super().__init__()
        self._o_BE = np.asarray(o_BE, float)
        self.DeclareVectorInputPort("plant_state", 13)
        self.DeclareVectorOutputPort("state", ESTIMATED_STATE_SIZE, self._calc)

    def _calc(self, context, output):
        output.SetFromVector(plant_state_to_tool_state(self.get_input_port(0).Eval(context),
                                                       self._o_BE))


def add_sensors(builder: DiagramBuilder, hx, sensors):
    """The IMU, the motion-capture system and the FT sensor with its Butterworth filter,
    on the outputs of the hexarotor plant ``hx``: ``(imu, mocap, ft, butterworth)``."""
    plant = hx.plant
    imu = builder.AddNamedSystem("imu", make_imu(sensors.imu, hx.body,
                                                 plant.gravity_field().gravity_vector()))
    builder.Connect(plant.get_body_poses_output_port(), imu.GetInputPort("body_poses"))
    builder.Connect(plant.get_body_spatial_velocities_output_port(),
                    imu.GetInputPort("body_spatial_velocities"))
    builder.Connect(plant.get_body_spatial_accelerations_output_port(),
                    imu.GetInputPort("body_spatial_accelerations"))
    mocap = builder.AddNamedSystem("mocap", make_mocap(sensors.mocap))
    builder.Connect(plant.get_state_output_port(), mocap.GetInputPort("plant_state"))
    ft = builder.AddNamedSystem("ft_sensor", make_ft_sensor(sensors.ft))
    builder.Connect(hx.ft_wrench.get_output_port(), ft.GetInputPort("wrench"))
    butter = builder.AddNamedSystem("ft_butterworth", make_butterworth(sensors.ft))
    builder.Connect(ft.GetOutputPort("wrench"), butter.get_input_port())
    return imu, mocap, ft, butter


def add_station_plant(builder: DiagramBuilder, scenario: Scenario):
    """What every station has: the plant of ``scenario`` with its rotors and wall, the
    exported inputs ``thrust_rate_command``, ``external_force`` and ``external_torque``,
    and the truth (``TrueState`` of the plant's tool, and the true tool force and torque:
    contact plus the applied wrench with the wall, the applied one alone without).
    Returns ``(HexarotorPlant, true_state, true_force, true_torque)``; the caller exports
    what it needs."""
    sim, robot = scenario.simulation, scenario.robot
    hx = add_hexarotor_plant(builder, robot, sim.plant, scenario.wall, sim.initial_position,
                             sim.initial_yaw_deg, sim.robot_model,
                             control_delay=sim.control_delay,
                             thrust_scale=scenario.mismatch.thrust_scale,
                             rotor_time_constant=sim.rotor_time_constant)
    plant = hx.plant
    builder.ExportInput(hx.actuators.get_input_port(), "thrust_rate_command")
    force_in = builder.ExportInput(hx.applier.GetInputPort("force"), "external_force")
    torque_in = builder.ExportInput(hx.applier.GetInputPort("torque"), "external_torque")
    # the truth uses the plant's tool (a mismatched one included; see apply_mismatch)
    true_state = builder.AddNamedSystem("true_state", TrueState(
        np.asarray(robot.tool_offset, float) + np.asarray(scenario.mismatch.tool_offset)))
    builder.Connect(plant.get_state_output_port(), true_state.get_input_port())
    if scenario.wall.enabled:
        true_force = builder.AddNamedSystem("true_force", ToolContactForce(
            hx.tool_tip.index(), plant.GetCollisionGeometriesForBody(hx.tool_tip)))
        builder.Connect(plant.get_contact_results_output_port(),
                        true_force.GetInputPort("contact_results"))
        builder.ConnectInput(force_in, true_force.GetInputPort("external_force"))
    else:
        # nothing to touch without the wall: the environment's force is the applied one
        true_force = builder.AddNamedSystem("true_force", PassThrough(3))
        builder.ConnectInput(force_in, true_force.get_input_port())
    if scenario.wall.enabled:
        true_torque = builder.AddNamedSystem("true_torque", ToolTorque(
            hx.tool_tip.index(), plant.GetCollisionGeometriesForBody(hx.tool_tip)))
        builder.Connect(plant.get_contact_results_output_port(),
                        true_torque.GetInputPort("contact_results"))
        builder.Connect(plant.get_body_poses_output_port(),
                        true_torque.GetInputPort("body_poses"))
        builder.ConnectInput(torque_in, true_torque.GetInputPort("external_torque"))
    else:
        true_torque = builder.AddNamedSystem("true_torque", PassThrough(3))
        builder.ConnectInput(torque_in, true_torque.get_input_port())
    return hx, true_state, true_force, true_torque


def make_hexarotor_station(scenario: Scenario, meshcat=None):
    """The station of ``scenario`` (see the module docstring).  Uses the sections
    ``robot``, ``simulation``, ``wall``, ``estimation``, ``sensors`` and, with a
    ``meshcat``, ``visualization``."""
    sim, robot = scenario.simulation, scenario.robot
    builder = DiagramBuilder()
    hx, true_state, true_force, true_torque = add_station_plant(builder, scenario)
    plant = hx.plant

    if uses_estimation(scenario):
        se = scenario.sensors
        imu, mocap, ft, butter = add_sensors(builder, hx, se)
        ukf = builder.AddNamedSystem("ukf", UkfEstimator(
            se.ukf, se.imu, se.mocap, initial_nominal_state(sim.initial_position,
                                                            sim.initial_yaw_deg),
            robot.tool_offset))
        builder.Connect(imu.GetOutputPort("measurement"), ukf.GetInputPort("imu_measurement"))
        builder.Connect(mocap.GetOutputPort("sample"), ukf.GetInputPort("mocap_sample"))
        force_path = builder.AddNamedSystem("force_path", ForcePath(se.ft))
        builder.Connect(butter.get_output_port(), force_path.GetInputPort("filtered_wrench"))
        builder.Connect(ukf.GetOutputPort("estimated_state"),
                        force_path.GetInputPort("estimated_state"))
        builder.ExportOutput(ukf.GetOutputPort("estimated_state"), "estimated_state")
        builder.ExportOutput(force_path.GetOutputPort("measured_force"), "measured_force")
        builder.ExportOutput(imu.GetOutputPort("measurement"), "imu_measurement")
        builder.ExportOutput(imu.GetOutputPort("bias"), "imu_bias")
        builder.ExportOutput(mocap.GetOutputPort("sample"), "mocap_sample")
        builder.ExportOutput(ft.GetOutputPort("wrench"), "ft_wrench")
        builder.ExportOutput(butter.get_output_port(), "filtered_wrench")
        for name, port in (("estimator_status", "estimator_status"),
                           ("body_estimate", "body_state"), ("covariance", "covariance"),
                           ("estimate_time", "estimate_time")):
            builder.ExportOutput(ukf.GetOutputPort(port), name)
    else:
        builder.ExportOutput(true_state.get_output_port(), "estimated_state")
        builder.ExportOutput(true_force.get_output_port(), "measured_force")
    builder.ExportOutput(true_state.get_output_port(), "true_state")
    builder.ExportOutput(true_force.get_output_port(), "true_force")
    builder.ExportOutput(hx.actuators.get_output_port(), "thrust")
    if uses_estimation(scenario):
        builder.ExportOutput(force_path.GetOutputPort("measured_torque"), "measured_torque")
    else:
        builder.ExportOutput(true_torque.get_output_port(), "measured_torque")
    builder.ExportOutput(true_torque.get_output_port(), "true_torque")
    builder.ExportOutput(plant.get_state_output_port(), "plant_state")
    builder.ExportOutput(plant.get_contact_results_output_port(), "contact_results")
    builder.ExportOutput(hx.scene_graph.get_query_output_port(), "query_object")
    if meshcat is not None:
        ApplyVisualizationConfig(scenario.visualization, builder, meshcat=meshcat)
    diagram = builder.Build()
    diagram.set_name("hexarotor_station")
    return diagram


def apply_station_mismatch(station, root_context, scenario: Scenario) -> None:
    """Set the station plant's Context parameters to ``scenario.mismatch`` (mass,
    inertia, centre of mass, tool frame; see :func:`apc_drake.hexarotor.plant.apply_mismatch`)
    in ``root_context``, the Context of the diagram holding the station.  ``run()`` calls
    it after ``SetRandomContext``; do the same in a diagram of your own."""
    plant = station_plant(station)
    apply_mismatch(plant, plant.GetMyMutableContextFromRoot(root_context), scenario.mismatch)


def station_plant(station):
    """The MultibodyPlant inside a station."""
    return station.GetSubsystemByName("plant")

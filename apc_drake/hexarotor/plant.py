"""The simulated hexarotor: MultibodyPlant + SceneGraph + Propeller + rotor actuators.

:func:`add_hexarotor_plant` adds to a ``DiagramBuilder``:

* a ``MultibodyPlant`` (configured by Drake's ``MultibodyPlantConfig``) holding the
  hexarotor's SDFormat model (body, tool tip, the ``ft_sensor`` fixed joint) and, when
  the wall is enabled, ``models/wall.sdf`` welded to the world with its face at
  ``x = wall.face_x``;
* Drake's ``Propeller`` system for the six tilted rotors (command = thrust in N);
* the rotor actuators (:func:`make_rotor_actuators`): :class:`RotorActuators`, which
  integrates the commanded thrust rates into thrusts with both the thrust and the
  thrust-rate limits enforced, behind a Drake ``DiscreteTimeDelay`` for the control-path
  latency;
* :class:`ToolWrenchApplier`, which turns a 3-vector force at the tool tip E (in W) and
  a 3-vector torque about E (in E) into one ``ExternallyAppliedSpatialForce``;
* :class:`FtSensorWrench`, which reads the ``ft_sensor`` joint reaction.

The plant's mass properties and tool geometry are those of the SDFormat file, as
written (nothing is rewritten); :func:`check_model_matches` verifies that they agree
with the :class:`RobotConfig` the controllers use.  The station
(:mod:`apc_drake.scenarios.station`) wraps all of this with the sensors.
"""

from __future__ import annotations

import dataclasses as dc
import importlib.resources
import os
from pathlib import Path

import numpy as np
from pydrake.common.value import Value
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.math import SpatialForce
from pydrake.multibody.parsing import Parser
from pydrake.multibody.tree import RotationalInertia, SpatialInertia
from pydrake.multibody.plant import (AddMultibodyPlant, ExternallyAppliedSpatialForce,
                                     ExternallyAppliedSpatialForceMultiplexer,
                                     MultibodyPlantConfig, Propeller)
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import DiscreteTimeDelay, LinearSystem

from apc_drake.config import ConfigError, RobotConfig, WallConfig
from apc_drake.hexarotor.allocation import NUM_ROTORS, RobotModel, propeller_infos


def models_dir() -> Path:
    """The folder with the SDFormat models and their ``package.xml``: the package data
    ``apc_drake.models`` (the repository's top-level ``models/``), or
    ``$APC_DRAKE_MODELS`` when set."""
    override = os.environ.get("APC_DRAKE_MODELS")
    if override:
        return Path(override)
    return Path(str(importlib.resources.files("apc_drake.models")))


HEXAROTOR_URL = "package://apc_drake/hexarotor.sdf"
WALL_URL = "package://apc_drake/wall.sdf"


def make_parser(plant) -> Parser:
    """A Parser whose PackageMap knows ``package://apc_drake`` (see :func:`models_dir`)."""
    folder = models_dir()
    if not (folder / "package.xml").is_file():
        raise FileNotFoundError(
            f"apc_drake models not found in {folder} (no package.xml): reinstall the package "
            "or set APC_DRAKE_MODELS to a folder with package.xml, hexarotor.sdf and wall.sdf")
    parser = Parser(plant)
    parser.package_map().AddPackageXml(str(folder / "package.xml"))
    return parser


def model_mass_properties(plant, context, body, tool_tip, ft_joint) -> dict:
    """Mass, centre of mass (in B), inertia about the body origin (in B) of body + tool
    tip, and the FT joint's position in B, from the plant in ``context``."""
    M = plant.CalcSpatialInertia(context, body.body_frame(), [body.index(), tool_tip.index()])
    X_BE = ft_joint.frame_on_parent().CalcPoseInBodyFrame(context)
    return {"mass": M.get_mass(), "com": np.asarray(M.get_com()),
            "inertia": M.CalcRotationalInertia().CopyToFullMatrix3(),
            "tool_offset": X_BE.translation()}


def check_model_matches(robot: RobotConfig, props: dict, source: str) -> None:
    """Raise :class:`ConfigError` when the plant's mass properties (``props``, from
    :func:`model_mass_properties`) disagree with ``robot`` beyond rounding."""
    def close(a, b):
        return np.allclose(a, b, rtol=1e-6, atol=1e-9)

    problems = []
    if not close(props["mass"], robot.mass):
        problems.append(f"robot.mass is {robot.mass:g} kg but the model has "
                        f"{props['mass']:.6g} kg")
    if not close(props["inertia"], np.diag(robot.inertia)):
        problems.append(f"robot.inertia is {list(robot.inertia)} kg m^2 but the model has "
                        f"{np.round(props['inertia'], 6).tolist()} about the body origin")
    if not np.allclose(props["com"], 0.0, atol=1e-9):
        problems.append(f"the model's centre of mass is at {np.round(props['com'], 6)} m in "
                        "B, not at the body origin the controllers assume")
    if not close(props["tool_offset"], robot.tool_offset):
        problems.append(f"robot.tool_offset is {list(robot.tool_offset)} m but the model's "
                        f"ft_sensor joint is at {np.round(props['tool_offset'], 6).tolist()}")
    if problems:
        raise ConfigError(f"robot: does not match the plant model {source}: "
                          + "; ".join(problems) + ". The plant takes these from its SDFormat "
                          "file; edit the file (or simulation.robot_model) or the robot section",
                          "robot")


def check_robot_model(robot: RobotConfig, robot_model_url: str) -> None:
    """Load the SDFormat model alone and check it against ``robot`` before any diagram
    is built: a URL that does not resolve, a file that does not parse, missing
    ``body`` / ``tool_tip`` / ``ft_sensor``, or mass properties that disagree with the
    robot section raise :class:`ConfigError` naming ``simulation.robot_model`` or the
    robot field."""
    from pydrake.multibody.plant import MultibodyPlant

    plant = MultibodyPlant(0.0)
    try:
        (model,) = make_parser(plant).AddModels(url=robot_model_url)
        body = plant.GetBodyByName("body", model)
        tool_tip = plant.GetBodyByName("tool_tip", model)
        ft_joint = plant.GetJointByName("ft_sensor", model)
        plant.Finalize()
    except (RuntimeError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"simulation.robot_model: cannot use {robot_model_url!r} (it needs "
                          f"links body and tool_tip and the fixed joint ft_sensor): {first}",
                          "simulation.robot_model") from None
    props = model_mass_properties(plant, plant.CreateDefaultContext(), body, tool_tip,
                                  ft_joint)
    check_model_matches(robot, props, robot_model_url)


class RotorActuators(LeafSystem):
    """Integrates commanded thrust rates into rotor thrusts, with limits.

    .. pydrake_system::

        name: RotorActuators
        input_ports:
        - thrust_rate_command
        output_ports:
        - thrust

    ``thrust_rate_command`` (6, N/s) is sampled every ``period`` seconds; each rate is
    clamped to the bounds of :meth:`RobotModel.thrust_rate_bounds` at the current thrust
    (constant, or thrust-dependent with rotor acceleration limits), the thrust is
    advanced by ``period * rate`` (exact for a held command) and clamped to
    [thrust_min, thrust_max].  ``thrust`` (6, N) is the discrete state; it starts at the
    hover thrusts (or ``initial_thrust``).

    Non-finite commands: a NaN or infinite entry is zero rate for that rotor (its
    thrust is held), so a broken command never reaches the propellers; the thrust
    stays finite and within its limits whatever the command.
    """

    def __init__(self, robot: RobotConfig | RobotModel, period: float, initial_thrust=None):
        super().__init__()
        model = robot if isinstance(robot, RobotModel) else RobotModel.from_config(robot)
        self._robot = model
        self._period = float(period)
        gamma0 = model.hover_thrust if initial_thrust is None else np.asarray(initial_thrust)
        self._command = self.DeclareVectorInputPort("thrust_rate_command", NUM_ROTORS)
        self._gamma = self.DeclareDiscreteState(np.clip(gamma0, model.thrust_min,
                                                        model.thrust_max))
        self.DeclarePeriodicDiscreteUpdateEvent(self._period, 0.0, self._update)
        self.DeclareStateOutputPort("thrust", self._gamma)
        # constant rate bounds are computed once (the update runs at the plant's rate)
        self._constant_bounds = (None if model.config.rotor_acceleration_limits else
                                 model.thrust_rate_bounds(np.zeros(NUM_ROTORS)))

    def _update(self, context, discrete_state):
        # np.maximum / np.minimum in place of np.clip (the same values, a third of the
        # time on 6-vectors)
        gamma = context.get_discrete_state(self._gamma).get_value()
        u = np.array(self._command.Eval(context), dtype=float)
        bad = ~np.isfinite(u)
        if bad.any():
            u[bad] = 0.0
        lo, hi = self._constant_bounds or self._robot.thrust_rate_bounds(gamma)
        np.minimum(np.maximum(u, lo, out=u), hi, out=u)
        u *= self._period
        u += gamma
        np.minimum(np.maximum(u, self._robot.thrust_min, out=u), self._robot.thrust_max,
                   out=u)
        discrete_state.get_mutable_vector(self._gamma).SetFromVector(u)


def make_rotor_actuators(robot: RobotConfig | RobotModel, period: float, initial_thrust=None,
                         delay_steps: int = 0):
    """The rotor-actuator block: :class:`RotorActuators`, and with ``delay_steps`` > 0 a
    Drake ``DiscreteTimeDelay`` of that many periods in front of it (the control-path
    latency: a command sampled at ``t`` acts from ``t + delay_steps * period``; zero
    rate, so the initial thrust held, before the first one arrives), as a Diagram
    ``rotor_actuators``.  Ports as :class:`RotorActuators`."""
    actuators = RotorActuators(robot, period, initial_thrust)
    if not delay_steps:
        return actuators
    builder = DiagramBuilder()
    # DiscreteTimeDelay(period, n) outputs after its update at t the sample it took at
    # t - n period; RotorActuators, updated at the same instants, reads the output of the
    # previous period: one period more, so n = delay_steps - 1
    delay = builder.AddNamedSystem("command_delay", DiscreteTimeDelay(
        float(period), int(delay_steps) - 1, NUM_ROTORS))
    builder.AddNamedSystem("actuators", actuators)
    builder.Connect(delay.get_output_port(), actuators.get_input_port())
    builder.ExportInput(delay.get_input_port(), "thrust_rate_command")
    builder.ExportOutput(actuators.get_output_port(), "thrust")
    diagram = builder.Build()
    diagram.set_name("rotor_actuators")
    return diagram


def make_rotor_lag(time_constant: float, period: float, initial_thrust) -> LinearSystem:
    """Motor + ESC dynamics: each rotor's real thrust follows its commanded thrust through
    a first-order lag of ``time_constant`` s, as a discrete Drake ``LinearSystem`` with the
    exact discretization at ``period`` (``x+ = a x + (1 - a) u``, ``y = x``,
    ``a = exp(-period / time_constant)``) whose default state is ``initial_thrust``, so
    that it starts in equilibrium at hover.  Input and output: 6 thrusts (N)."""
    a = float(np.exp(-period / time_constant))
    I = np.eye(NUM_ROTORS)
    lag = LinearSystem(a * I, (1.0 - a) * I, I, np.zeros((NUM_ROTORS, NUM_ROTORS)), period)
    lag.configure_default_state(np.asarray(initial_thrust, float))
    return lag


class ToolWrenchApplier(LeafSystem):
    """A force and a torque at the tool tip E as one ``ExternallyAppliedSpatialForce``.

    .. pydrake_system::

        name: ToolWrenchApplier
        input_ports:
        - force
        - torque
        - body_poses
        output_ports:
        - spatial_forces

    ``force`` (3, N) is the force *on* the tool tip, in W, applied at E.  ``torque`` (3,
    N m) is the torque *on* the tool tip about E, in E (the tool frame is the tip body's
    frame); unconnected, none.  ``body_poses`` (the plant's) gives R_WE; it is read only
    while the torque is not zero.  (One system for both: its Python callback runs at
    every plant step, and one costs half of two; ``benchmarks/bench_loop.py``.)
    """

    def __init__(self, tool_body_index):
        super().__init__()
        self._force_port = self.DeclareVectorInputPort("force", 3)
        self._torque_port = self.DeclareVectorInputPort("torque", 3)
        self._poses_port = self.DeclareAbstractInputPort("body_poses",
                                                         Value([RigidTransform()]))
        self._tool = int(tool_body_index)
        self._applied = ExternallyAppliedSpatialForce()   # reused: set_value copies it
        self._applied.body_index = tool_body_index
        self._applied.p_BoBq_B = _ZERO3
        self.DeclareAbstractOutputPort(
            "spatial_forces", lambda: Value([ExternallyAppliedSpatialForce()]), self._calc)

    def _calc(self, context, output):
        torque_W = _ZERO3
        if self._torque_port.HasValue(context):
            tau_E = self._torque_port.Eval(context)
            if tau_E.any():
                R_WE = self._poses_port.Eval(context)[self._tool].rotation().matrix()
                torque_W = R_WE @ tau_E
        self._applied.F_Bq_W = SpatialForce(torque_W, self._force_port.Eval(context))
        output.set_value([self._applied])


_ZERO3 = np.zeros(3)


class FtSensorWrench(LeafSystem):
    """The ``ft_sensor`` joint reaction as a 6-vector.

    .. pydrake_system::

        name: FtSensorWrench
        input_ports:
        - reaction_forces
        output_ports:
        - wrench

    ``wrench`` = [torque (3, N m); force (3, N)]: the spatial force of the body on the
    tool tip at the joint frame E, expressed in E (Drake's ``F_CJc_Jc`` for the child
    tool_tip).  It includes the tool tip's own weight and inertial force.
    """

    def __init__(self, joint_index):
        super().__init__()
        self._joint_index = int(joint_index)
        self._port = self.DeclareAbstractInputPort("reaction_forces", Value([SpatialForce()]))
        self.DeclareVectorOutputPort("wrench", 6, self._calc)

    def _calc(self, context, output):
        F = self._port.Eval(context)[self._joint_index]
        output.SetFromVector(F.get_coeffs())      # [torque; force]


@dc.dataclass
class HexarotorPlant:
    """Handles to what :func:`add_hexarotor_plant` added."""

    plant: object
    scene_graph: object
    body: object
    tool_tip: object
    ft_joint: object
    propeller: Propeller
    actuators: object        # make_rotor_actuators: RotorActuators, or with a delay a Diagram
    applier: ToolWrenchApplier
    ft_wrench: FtSensorWrench
    model: RobotModel


def set_tip_contact(plant, scene_graph, tool_tip, wall: WallConfig) -> None:
    """Replace the point-contact stiffness and relaxation time of the tool tip's
    collision geometry with ``wall.tip_stiffness`` / ``wall.tip_relaxation_time`` where
    these are set (> 0); the model's other contact properties stay.  Before Finalize."""
    if not (wall.tip_stiffness > 0 or wall.tip_relaxation_time > 0):
        return
    from pydrake.geometry import ProximityProperties, RoleAssign

    inspector = scene_graph.model_inspector()
    for geometry in plant.GetCollisionGeometriesForBody(tool_tip):
        props = ProximityProperties(inspector.GetProximityProperties(geometry))
        if wall.tip_stiffness > 0:
            props.UpdateProperty("material", "point_contact_stiffness", wall.tip_stiffness)
        if wall.tip_relaxation_time > 0:
            props.UpdateProperty("material", "relaxation_time", wall.tip_relaxation_time)
        scene_graph.AssignRole(plant.get_source_id(), geometry, props, RoleAssign.kReplace)


def add_hexarotor_plant(builder: DiagramBuilder, robot: RobotConfig,
                        plant_config: MultibodyPlantConfig, wall: WallConfig | None = None,
                        initial_position=(0.0, 0.0, 1.0), initial_yaw_deg: float = 0.0,
                        robot_model_url: str = HEXAROTOR_URL, initial_thrust=None,
                        check_model: bool = True, control_delay: float = 0.0,
                        thrust_scale: float = 1.0,
                        rotor_time_constant: float = 0.0) -> HexarotorPlant:
    """Add the plant, rotors, actuators, the tool-wrench applier and the FT readout.

    ``robot`` gives the rotors and their limits; the mass properties come from the
    model at ``robot_model_url`` and, with ``check_model``, must agree with ``robot``
    (:func:`check_model_matches`).  The actuators step at the plant's time step (or
    1 ms for a continuous plant) and act on a command ``control_delay`` s after it
    arrives (rounded to whole steps).  ``thrust_scale`` multiplies every propeller's
    thrust and moment (a thrust-coefficient mismatch; the other mismatches are Context
    parameters, :func:`apply_mismatch`).  With ``rotor_time_constant > 0`` the
    propellers get the commanded thrust through :func:`make_rotor_lag` (the ``thrust``
    the actuators output stays the commanded one).  Unconnected inputs left for the caller:
    ``actuators`` ``thrust_rate_command`` and ``applier`` ``force`` and ``torque``.
    """
    model = RobotModel.from_config(robot)
    model.check_hover()
    plant, scene_graph = AddMultibodyPlant(plant_config, builder)
    parser = make_parser(plant)
    (hexarotor,) = parser.AddModels(url=robot_model_url)
    if wall is not None and wall.enabled:
        (wall_model,) = parser.AddModels(url=WALL_URL)
        # turned about y through the pivot [face_x, 0, tilt_height] (WallConfig.tilt_deg)
        R = RotationMatrix.MakeYRotation(np.radians(wall.tilt_deg))
        pivot = np.array([wall.face_x, 0.0, wall.tilt_height])
        plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("wall", wall_model),
                         RigidTransform(R, pivot + R @ np.array([0.0, 0.0, -wall.tilt_height])))
    body = plant.GetBodyByName("body", hexarotor)
    tool_tip = plant.GetBodyByName("tool_tip", hexarotor)
    if wall is not None:
        set_tip_contact(plant, scene_graph, tool_tip, wall)
    ft_joint = plant.GetJointByName("ft_sensor", hexarotor)
    plant.SetDefaultFloatingBaseBodyPose(body, RigidTransform(
        RollPitchYaw(0.0, 0.0, np.deg2rad(initial_yaw_deg)), np.asarray(initial_position, float)))
    plant.Finalize()
    if check_model:
        props = model_mass_properties(plant, plant.CreateDefaultContext(), body, tool_tip,
                                      ft_joint)
        check_model_matches(robot, props, robot_model_url)

    propeller = builder.AddNamedSystem("propellers", Propeller(propeller_infos(
        model, body.index(), thrust_scale)))
    period = plant.time_step() if plant.time_step() > 0 else 1e-3
    actuators = builder.AddNamedSystem("rotor_actuators", make_rotor_actuators(
        model, period, initial_thrust, delay_steps=int(round(control_delay / period))))
    applier = builder.AddNamedSystem("tool_wrench_applier", ToolWrenchApplier(tool_tip.index()))
    mux = builder.AddNamedSystem("applied_force_mux", ExternallyAppliedSpatialForceMultiplexer(2))
    ft = builder.AddNamedSystem("ft_wrench", FtSensorWrench(ft_joint.index()))

    if rotor_time_constant > 0.0:
        gamma0 = np.clip(model.hover_thrust if initial_thrust is None else
                         np.asarray(initial_thrust, float), model.thrust_min, model.thrust_max)
        lag = builder.AddNamedSystem("rotor_lag", make_rotor_lag(rotor_time_constant, period,
                                                                 gamma0))
        builder.Connect(actuators.get_output_port(), lag.get_input_port())
        builder.Connect(lag.get_output_port(), propeller.get_command_input_port())
    else:
        builder.Connect(actuators.get_output_port(), propeller.get_command_input_port())
    builder.Connect(plant.get_body_poses_output_port(), propeller.get_body_poses_input_port())
    builder.Connect(propeller.get_spatial_forces_output_port(), mux.get_input_port(0))
    builder.Connect(applier.get_output_port(), mux.get_input_port(1))
    builder.Connect(plant.get_body_poses_output_port(), applier.GetInputPort("body_poses"))
    builder.Connect(mux.get_output_port(), plant.get_applied_spatial_force_input_port())
    builder.Connect(plant.get_reaction_forces_output_port(), ft.get_input_port())
    return HexarotorPlant(plant, scene_graph, body, tool_tip, ft_joint, propeller, actuators,
                          applier, ft, model)


def apply_mismatch(plant, plant_context, mismatch) -> None:
    """Set the plant's Context parameters to a mismatched robot
    (:class:`apc_drake.config.MismatchConfig`): the body's mass, central rotational
    inertia and centre of mass, and the pose of the tool's sensor frame (the parent frame
    of the ``ft_sensor`` joint).  The thrust scale is a build-time setting
    (``add_hexarotor_plant(thrust_scale=...)``).  Call after ``SetRandomContext``."""
    body = plant.GetBodyByName("body")
    M = body.CalcSpatialInertiaInBodyFrame(plant_context)
    m, p = M.get_mass(), M.get_com()
    I_cm = M.CalcRotationalInertia().ShiftToCenterOfMass(m, p).CopyToFullMatrix3()
    I_new = _rotational_inertia(I_cm * float(mismatch.inertia_scale))
    body.SetSpatialInertiaInBodyFrame(plant_context, SpatialInertia.MakeFromCentralInertia(
        m * mismatch.mass_scale, p + np.asarray(mismatch.com_offset, float), I_new))
    frame = plant.GetJointByName("ft_sensor").frame_on_parent()
    X = frame.GetPoseInParentFrame(plant_context)
    frame.SetPoseInParentFrame(plant_context, RigidTransform(
        X.rotation(), X.translation() + np.asarray(mismatch.tool_offset, float)))


def _rotational_inertia(matrix):
    """A RotationalInertia from a symmetric 3x3 matrix."""
    I = np.asarray(matrix, float)
    return RotationalInertia(I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2])

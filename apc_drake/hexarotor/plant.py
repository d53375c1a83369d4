"""The simulated hexarotor as a Drake diagram: MultibodyPlant + SceneGraph + Propeller.

:func:`add_hexarotor_plant` adds to a ``DiagramBuilder``:

* a ``MultibodyPlant`` (configured by ``scenario.simulation.plant``, Drake's
  ``MultibodyPlantConfig``) holding ``models/hexarotor.sdf`` (body, tool tip, the
  ``ft_sensor`` fixed joint) and, when ``scenario.wall.enabled``, ``models/wall.sdf``
  welded to the world with its face at ``x = wall.face_x``;
* Drake's ``Propeller`` system for the six tilted rotors (command = thrust in N);
* :class:`RotorActuators`, which integrates the commanded thrust rates into thrusts
  with both the thrust and the thrust-rate limits enforced;
* :class:`ToolForceApplier`, which turns a 3-vector force at the tool tip E (in W)
  into an ``ExternallyAppliedSpatialForce``;
* :class:`FtSensorWrench`, which reads the ``ft_sensor`` joint reaction.

:func:`make_plant_diagram` wraps the same in a Diagram with exported ports.
"""

from __future__ import annotations

import dataclasses as dc
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
from pydrake.common.value import Value
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.math import SpatialForce
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import (AddMultibodyPlant, ExternallyAppliedSpatialForce,
                                     ExternallyAppliedSpatialForceMultiplexer, Propeller)
from pydrake.systems.framework import DiagramBuilder, LeafSystem

from apc_drake.config import RobotConfig, Scenario
from apc_drake.hexarotor.allocation import NUM_ROTORS, hover_thrusts, propeller_infos

MODELS_DIR = Path(os.environ.get("APC_DRAKE_MODELS",
                                 Path(__file__).resolve().parents[2] / "models"))
"""The SDFormat models (``package://apc_drake/...`` through :func:`make_parser`): the
repository's ``models/`` (install with ``pip install -e``), or ``$APC_DRAKE_MODELS``."""

HEXAROTOR_URL = "package://apc_drake/hexarotor.sdf"
ET.register_namespace("drake", "http://drake.mit.edu")
WALL_URL = "package://apc_drake/wall.sdf"


def make_parser(plant) -> Parser:
    """A Parser whose PackageMap knows ``package://apc_drake`` (models/)."""
    if not (MODELS_DIR / "package.xml").is_file():
        raise FileNotFoundError(
            f"apc_drake models not found in {MODELS_DIR}: install the package from its "
            "repository with 'pip install -e .' or set APC_DRAKE_MODELS to its models/ folder")
    parser = Parser(plant)
    parser.package_map().AddPackageXml(str(MODELS_DIR / "package.xml"))
    return parser


def _inertia_split(robot: RobotConfig):
    """Body and tool-tip inertial parameters such that their union has mass
    ``robot.mass``, centre of mass at the body origin and inertia diag(robot.inertia)."""
    o = np.asarray(robot.tool_offset, float)
    m_t, r = robot.tool_tip_mass, robot.tool_tip_radius
    c_t = o - np.array([r, 0.0, 0.0])          # tip centre in B (sphere centre)
    I_sphere = 0.4 * m_t * r * r
    I_tip_O = I_sphere * np.eye(3) + m_t * (c_t @ c_t * np.eye(3) - np.outer(c_t, c_t))
    m_b = robot.mass - m_t
    c_b = -m_t * c_t / m_b
    I_body_O = np.diag(robot.inertia) - I_tip_O
    I_body_c = I_body_O - m_b * (c_b @ c_b * np.eye(3) - np.outer(c_b, c_b))
    if np.any(np.linalg.eigvalsh(I_body_c) <= 0.0):
        raise ValueError("robot.inertia: too small for the tool tip at robot.tool_offset "
                         "(the airframe's own inertia would not be positive)")
    return m_b, c_b, I_body_c, m_t, I_sphere


def _fmt(*values) -> str:
    return " ".join(repr(float(v)) for v in values)


def hexarotor_sdf(robot: RobotConfig) -> str:
    """``models/hexarotor.sdf`` with the inertial, tool-offset and tip numbers of ``robot``."""
    tree = ET.parse(MODELS_DIR / "hexarotor.sdf")
    model = tree.getroot().find("model")
    m_b, c_b, I_b, m_t, I_s = _inertia_split(robot)
    r = robot.tool_tip_radius

    def set_inertial(link, mass, com, inertia):
        inertial = link.find("inertial")
        inertial.find("pose").text = _fmt(*com, 0, 0, 0)
        inertial.find("mass").text = repr(float(mass))
        el = inertial.find("inertia")
        for tag, (i, j) in {"ixx": (0, 0), "iyy": (1, 1), "izz": (2, 2), "ixy": (0, 1),
                            "ixz": (0, 2), "iyz": (1, 2)}.items():
            el.find(tag).text = repr(float(inertia[i, j]))

    links = {link.get("name"): link for link in model.findall("link")}
    set_inertial(links["body"], m_b, c_b, I_b)
    set_inertial(links["tool_tip"], m_t, [-r, 0.0, 0.0], I_s * np.eye(3))
    for element in links["tool_tip"].findall("visual") + links["tool_tip"].findall("collision"):
        element.find("pose").text = _fmt(-r, 0, 0, 0, 0, 0)
        element.find("geometry/sphere/radius").text = repr(float(r))
    o = robot.tool_offset
    for frame in model.findall("frame"):
        if frame.get("name") == "ft_sensor_frame":
            frame.find("pose").text = _fmt(*o, 0, 0, 0)
    return ET.tostring(tree.getroot(), encoding="unicode")


class RotorActuators(LeafSystem):
    """Integrates commanded thrust rates into rotor thrusts, with limits.

    .. pydrake_system::

        name: RotorActuators
        input_ports:
        - thrust_rate_command
        output_ports:
        - thrust

    ``thrust_rate_command`` (6, N/s) is sampled every ``period`` seconds; each rate is
    clamped to the bounds of :meth:`RobotConfig.thrust_rate_bounds` at the current
    thrust, the thrust is advanced by ``period * rate`` (exact for a held command) and
    clamped to [thrust_min, thrust_max].  ``thrust`` (6, N) is the discrete state.
    A non-finite command entry is treated as zero rate for that rotor (hold the thrust).
    """

    def __init__(self, robot: RobotConfig, period: float, initial_thrust=None):
        super().__init__()
        self._robot = robot
        self._period = float(period)
        gamma0 = hover_thrusts(robot) if initial_thrust is None else np.asarray(initial_thrust)
        self.DeclareVectorInputPort("thrust_rate_command", NUM_ROTORS)
        state = self.DeclareDiscreteState(np.clip(gamma0, robot.thrust_min, robot.thrust_max))
        self.DeclarePeriodicDiscreteUpdateEvent(self._period, 0.0, self._update)
        self.DeclareStateOutputPort("thrust", state)

    def _update(self, context, discrete_state):
        gamma = context.get_discrete_state_vector().value()
        u = np.array(self.get_input_port(0).Eval(context), dtype=float)
        u[~np.isfinite(u)] = 0.0
        lo, hi = self._robot.thrust_rate_bounds(gamma)
        u = np.clip(u, lo, hi)
        gamma_next = np.clip(gamma + self._period * u, self._robot.thrust_min,
                             self._robot.thrust_max)
        discrete_state.set_value(gamma_next)


class ToolForceApplier(LeafSystem):
    """A force at the tool tip E, given in W, as an ``ExternallyAppliedSpatialForce``.

    .. pydrake_system::

        name: ToolForceApplier
        input_ports:
        - force
        output_ports:
        - spatial_forces

    ``force`` (3, N) is the force *on* the tool tip, in W, applied at E.
    """

    def __init__(self, tool_body_index):
        super().__init__()
        self._body_index = tool_body_index
        self.DeclareVectorInputPort("force", 3)
        self.DeclareAbstractOutputPort(
            "spatial_forces", lambda: Value([ExternallyAppliedSpatialForce()]), self._calc)

    def _calc(self, context, output):
        f = self.get_input_port(0).Eval(context)
        applied = ExternallyAppliedSpatialForce()
        applied.body_index = self._body_index
        applied.p_BoBq_B = np.zeros(3)
        applied.F_Bq_W = SpatialForce(np.zeros(3), np.asarray(f, float))
        output.set_value([applied])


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
        self.DeclareAbstractInputPort("reaction_forces", Value([SpatialForce()]))
        self.DeclareVectorOutputPort("wrench", 6, self._calc)

    def _calc(self, context, output):
        F = self.get_input_port(0).Eval(context)[self._joint_index]
        output.SetFromVector(np.r_[F.rotational(), F.translational()])


@dc.dataclass
class HexarotorPlant:
    """Handles to what :func:`add_hexarotor_plant` added."""

    plant: object
    scene_graph: object
    body: object
    tool_tip: object
    ft_joint: object
    propeller: Propeller
    actuators: RotorActuators
    force_applier: ToolForceApplier
    ft_wrench: FtSensorWrench


def add_hexarotor_plant(builder: DiagramBuilder, scenario: Scenario,
                        initial_thrust=None) -> HexarotorPlant:
    """Add the plant, rotors, actuators and the tool-force applier to ``builder``.

    Unconnected inputs left for the caller: ``actuators`` ``thrust_rate_command`` and
    ``force_applier`` ``force``.
    """
    robot = scenario.robot
    plant, scene_graph = AddMultibodyPlant(scenario.simulation.plant, builder)
    parser = make_parser(plant)
    (hexarotor,) = parser.AddModelsFromString(hexarotor_sdf(robot), "sdf")
    if scenario.wall.enabled:
        (wall,) = parser.AddModels(url=WALL_URL)
        plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("wall", wall),
                         RigidTransform([scenario.wall.face_x, 0.0, 0.0]))
    body = plant.GetBodyByName("body", hexarotor)
    tool_tip = plant.GetBodyByName("tool_tip", hexarotor)
    ft_joint = plant.GetJointByName("ft_sensor", hexarotor)
    sim = scenario.simulation
    plant.SetDefaultFloatingBaseBodyPose(body, RigidTransform(
        RollPitchYaw(0.0, 0.0, np.deg2rad(sim.initial_yaw_deg)), sim.initial_position))
    plant.Finalize()

    propeller = builder.AddNamedSystem("propellers", Propeller(propeller_infos(robot, body.index())))
    period = plant.time_step() if plant.time_step() > 0 else 1.0 / scenario.nmpc.rate
    actuators = builder.AddNamedSystem("rotor_actuators",
                                       RotorActuators(robot, period, initial_thrust))
    applier = builder.AddNamedSystem("tool_force_applier", ToolForceApplier(tool_tip.index()))
    mux = builder.AddNamedSystem("applied_force_mux", ExternallyAppliedSpatialForceMultiplexer(2))
    ft = builder.AddNamedSystem("ft_wrench", FtSensorWrench(ft_joint.index()))

    builder.Connect(actuators.get_output_port(), propeller.get_command_input_port())
    builder.Connect(plant.get_body_poses_output_port(), propeller.get_body_poses_input_port())
    builder.Connect(propeller.get_spatial_forces_output_port(), mux.get_input_port(0))
    builder.Connect(applier.get_output_port(), mux.get_input_port(1))
    builder.Connect(mux.get_output_port(), plant.get_applied_spatial_force_input_port())
    builder.Connect(plant.get_reaction_forces_output_port(), ft.get_input_port())
    return HexarotorPlant(plant, scene_graph, body, tool_tip, ft_joint, propeller, actuators,
                          applier, ft)


def make_plant_diagram(scenario: Scenario, initial_thrust=None):
    """The open-loop plant as one Diagram; returns (diagram, HexarotorPlant).

    Exported input ports: ``thrust_rate_command`` (6, N/s), ``external_force`` (3, N, on
    the tool tip at E, in W).  Output ports: ``thrust`` (6, N), ``plant_state``
    (MultibodyPlant state: q_WB (4), p_WB (3), w_WB_W (3), v_WB_W (3)), ``ft_wrench``
    (6), ``contact_results`` and ``body_poses`` (abstract).
    """
    builder = DiagramBuilder()
    hx = add_hexarotor_plant(builder, scenario, initial_thrust)
    builder.ExportInput(hx.actuators.get_input_port(), "thrust_rate_command")
    builder.ExportInput(hx.force_applier.get_input_port(), "external_force")
    builder.ExportOutput(hx.actuators.get_output_port(), "thrust")
    builder.ExportOutput(hx.plant.get_state_output_port(), "plant_state")
    builder.ExportOutput(hx.ft_wrench.get_output_port(), "ft_wrench")
    builder.ExportOutput(hx.plant.get_contact_results_output_port(), "contact_results")
    builder.ExportOutput(hx.plant.get_body_poses_output_port(), "body_poses")
    diagram = builder.Build()
    diagram.set_name("hexarotor_plant")
    return diagram, hx


def plant_state_to_model_state(plant_state, thrust, force, robot: RobotConfig) -> np.ndarray:
    """Map the MultibodyPlant state of the free body to the prediction-model state x (22).

    ``plant_state`` = [q_WB (w first), p_WB, w_WB_W, v_WB_W]; ``force`` is f_c in W.
    """
    from apc_drake.hexarotor.model import X, rotation_matrix

    plant_state = np.asarray(plant_state, float)
    q = plant_state[0:4] / np.linalg.norm(plant_state[0:4])
    R = rotation_matrix(q)
    w_W = plant_state[7:10]
    o_W = R @ np.asarray(robot.tool_offset, float)
    out = np.empty(X.size)
    out[X.p] = plant_state[4:7] + o_W
    out[X.v] = plant_state[10:13] + np.array([w_W[1] * o_W[2] - w_W[2] * o_W[1],
                                              w_W[2] * o_W[0] - w_W[0] * o_W[2],
                                              w_W[0] * o_W[1] - w_W[1] * o_W[0]])
    out[X.q] = q
    out[X.w] = R.T @ w_W
    out[X.gamma] = thrust
    out[X.f] = force
    return out

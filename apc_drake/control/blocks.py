"""The two controllers as Drake blocks with identical ports.

Both present, from the outside:

.. pydrake_system::

    name: controller (PAC or SoTA)
    input_ports:
    - estimated_state
    - thrust
    - contact_force
    - reference
    - contact_torque
    output_ports:
    - thrust_rate_command
    - prediction
    - solver_status
    - impedance_state
    - rotational_impedance_state

* ``estimated_state`` (13): [p_WE (m), v_WE (m/s), q_WB (w first), w_WB_B (rad/s)].
* ``thrust`` (6, N): the rotor thrusts (actuator state).
* ``contact_force`` (3, N): f_c, the force on the end effector, in W.
* ``reference`` ((N+1) x 19, row-major): the motion reference at the shooting nodes,
  rows [p_r, v_r, a_r, q_r, w_r, w_dot_r] (see :class:`apc_drake.nmpc.ocp.REF`).
* ``contact_torque`` (3, N m): tau, the environment's torque on the tool tip about E, in
  E.  Read only with ``impedance.rotational.enabled`` (then it must be connected): PAC
  holds it over its horizon in the robot's eq. 2b and drives its rotational impedance
  state with it; SoTA's rotational admittance filter turns it into attitude, rate and
  acceleration offsets of the reference, and its tracking NMPC holds it in eq. 2b.
* ``surface`` (only with ``nmpc.force_model: environment``): the estimated contact
  surface (:data:`apc_drake.sensing.surface.SURFACE_FIELDS`, the
  :class:`apc_drake.sensing.surface.SurfaceEstimator`'s output), read at every update
  into the prediction model's parameters (:meth:`apc_drake.nmpc.ocp.OcpModel.set_surface`);
  an estimate the estimator marks not credible is not used: the prediction holds the
  measured force at the tool instead (counted in the surface's ``not_credible``).
* ``thrust_rate_command`` (6, N/s), held between the 250 Hz updates (with
  ``nmpc.solve_time_as_delay``, the previous command until the step's measured solve
  time has passed).
* ``prediction`` ((N+1) x nx): the NMPC's predicted state trajectory (PAC: nx = 28 with
  chi; SoTA: nx = 22 plus the held filter offset appended so both are 28 wide).
* ``solver_status`` (see :data:`SOLVER_STATUS_FIELDS`); solve times are kept outside the
  Context (:meth:`NmpcSystem.timing_log`).
* ``impedance_state`` (6): [delta, delta_dot] the controller uses at the current time
  (PAC: its last chi_0 propagated to now with the held force, which is exactly the chi_0
  of its next update; SoTA: the admittance filter's state).
* ``rotational_impedance_state`` (6): [theta, theta_dot] (rad, rad/s, in E), the same for
  the rotational impedance (zero when it is off).

PAC (:class:`NmpcSystem` with the impedance model) is one LeafSystem.  SoTA
(:func:`make_controller` with ``"sota"``) is a Diagram: the admittance filter (a Drake
discrete ``LinearSystem`` from force to [delta, delta_dot, delta_ddot]), a
``MatrixGain`` + ``Adder`` that add the offsets to every node of the reference (held
constant over the horizon), and :class:`NmpcSystem` in tracking mode.  The force model
(``nmpc.force_model``) is that of both NMPCs' predictions; the admittance filter only ever
sees the measured force (``contact_force``), whatever the force model.
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np
import scipy.linalg
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import Adder, Demultiplexer, LinearSystem, MatrixGain

from apc_drake.config import ImpedanceConfig, NmpcConfig, RobotConfig
from apc_drake.hexarotor.model import CHI, X, impedance_matrices, mass_spring_damper
from apc_drake.hexarotor.tool import ESTIMATED_STATE_SIZE
from apc_drake.hexarotor.rotation import quat_exp, quat_multiply
from apc_drake.nmpc.models.rotational import TAU
from apc_drake.nmpc.ocp import REF, OcpModel
from apc_drake.nmpc.rti import STATUS_INVALID_INPUT, NmpcController, NmpcMemory

SOLVER_STATUS_FIELDS = ("status", "qp_status", "qp_iterations", "failures", "inaccurate",
                        "qp_cond", "deadline_fallbacks")
"""Entries of the ``solver_status`` port.  ``status``: 0 ok, 1 QP failed (fallback to the
shifted previous solution), 2 invalid input, 3 inaccurate QP (applied, counted),
4 the deadline fallback with ``nmpc.deadline_fallback`` (the QP stopped in time, its
point applied, or the step over its deadline, the shifted previous solution applied:
:meth:`apc_drake.nmpc.rti.NmpcController.control`); ``qp_cond``: the condition
number of the step's QP (:class:`apc_drake.nmpc.qp.QpSolution`; nan without a QP);
``deadline_fallbacks``: running count of status 4;
``qp_status``: the :class:`apc_drake.nmpc.qp.QpStatus` of the step's QP (0 exact
unconstrained, 1 constrained and KKT-verified, 2 inaccurate, 3 iteration limit,
4 infeasible, 5 not convex, 6 non-finite, 7 stopped at its deadline; -1 no QP);
``failures`` and ``inaccurate`` are running counts.  Solve times are not part of the Context: see
:meth:`NmpcSystem.timing_log`."""
TIMING_FIELDS = ("t", "linearize_ms", "condense_ms", "qp_ms", "total_ms", "step_ms")
"""Columns of :meth:`NmpcSystem.timing_log`: the update time (s), the RTI step's parts and
total (ms), and ``step_ms``, the whole control step, which the deadline
(``nmpc.step_budget``, default the control period) applies to."""
PREDICTION_WIDTH = X.size + CHI.size


def initial_memory(controller: NmpcController) -> NmpcMemory:
    """The memory of ``controller`` before its first step (with the rotational impedance
    in PAC's model, chi has its 12 entries)."""
    m = controller.initial_memory()
    ocp = controller.ocp
    if ocp.use_impedance and ocp.chi_size != m.chi.size:
        m = dc.replace(m, chi=np.zeros(ocp.chi_size))
    return m


def hold_torque(ocp: OcpModel, memory: NmpcMemory, x_robot) -> NmpcMemory:
    """The memory after a step of PAC with the rotational impedance, with the held input
    of eq. 6e completed.  The RTI records the force it held, for the next step's chi_0;
    the rotational chi is driven by the torque too, so the held input is [f, tau]
    (``ocp.held``; the torque zero, as the RTI's force, after an invalid input).  Any
    other controller's memory is returned as it is."""
    if not (ocp.rotational and ocp.use_impedance) or memory.chi_force is None:
        return memory
    chi, f = memory.chi_force
    tau = np.zeros(3) if memory.status == STATUS_INVALID_INPUT else np.asarray(x_robot)[TAU]
    return dc.replace(memory, chi_force=(chi, np.r_[f[:3], tau]))


class NmpcSystem(LeafSystem):
    """The RTI NMPC as a periodic block (PAC with ``use_impedance``, else tracking).

    Built from its own config sections (``robot``, ``nmpc``, ``impedance``), usable in
    any diagram.  The controller's memory is one abstract state, an immutable
    :class:`apc_drake.nmpc.rti.NmpcMemory` replaced by a periodic unrestricted update
    at ``nmpc.rate`` (first update at ``offset`` s), so a Context fully determines the
    controller and a reset Context reruns identically.  Wall-clock solve times are
    recorded outside the Context (:meth:`timing_log`).  See the module docstring for
    the ports.
    """

    def __init__(self, robot: RobotConfig, nmpc: NmpcConfig,
                 impedance: ImpedanceConfig | None = None, use_impedance: bool = True,
                 offset: float = 0.0):
        super().__init__()
        self.ocp = OcpModel(robot, nmpc, impedance, use_impedance)
        self.period = 1.0 / nmpc.rate
        self.offset = float(offset)
        self.controller = NmpcController(self.ocp, self.period)
        N = self.ocp.N
        self._ref_size = (N + 1) * REF.size
        self._ports = (self.DeclareVectorInputPort("estimated_state", ESTIMATED_STATE_SIZE),
                       self.DeclareVectorInputPort("thrust", 6),
                       self.DeclareVectorInputPort("contact_force", 3),
                       self.DeclareVectorInputPort("reference", self._ref_size),
                       self.DeclareVectorInputPort("contact_torque", 3))
        self._surface = None
        if self.ocp.uses_surface:
            from apc_drake.sensing.surface import SURFACE_FIELDS

            self._surface = self.DeclareVectorInputPort("surface", len(SURFACE_FIELDS))
        self._mem = self.DeclareAbstractState(AbstractValue.Make(self.initial_memory()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(self.period, self.offset, self._update)
        deps = {self.abstract_state_ticket(self._mem)}
        # with the solve time fed back as delay the command depends on the time
        self.DeclareVectorOutputPort("thrust_rate_command", 6, self._calc_command,
                                     prerequisites_of_calc=deps | {self.time_ticket()}
                                     if nmpc.solve_time_as_delay else deps)
        self.DeclareVectorOutputPort("prediction", (N + 1) * PREDICTION_WIDTH,
                                     self._calc_prediction, prerequisites_of_calc=deps)
        self.DeclareVectorOutputPort("solver_status", len(SOLVER_STATUS_FIELDS),
                                     self._calc_status, prerequisites_of_calc=deps)
        self.DeclareVectorOutputPort("impedance_state", CHI.size, self._calc_chi,
                                     prerequisites_of_calc=deps | {self.time_ticket()})
        self.DeclareVectorOutputPort("rotational_impedance_state", 6, self._calc_theta,
                                     prerequisites_of_calc=deps | {self.time_ticket()})
        self._timings = []

    def initial_memory(self) -> NmpcMemory:
        """The controller's memory before its first update (:func:`initial_memory`)."""
        return initial_memory(self.controller)

    def memory(self, context) -> NmpcMemory:
        """The controller's memory in this system's ``context``."""
        return context.get_abstract_state(self._mem).get_value()

    def timing_log(self) -> np.ndarray:
        """Wall-clock timings of every update so far, rows :data:`TIMING_FIELDS`."""
        return np.array(self._timings, float).reshape(-1, len(TIMING_FIELDS))

    def clear_timing_log(self) -> None:
        self._timings = []

    def _update(self, context, state):
        m = self.memory(context)
        ocp = self.ocp
        x = np.empty(ocp.robot_size)
        x[:X.gamma.start] = self._ports[0].Eval(context)
        x[X.gamma] = self._ports[1].Eval(context)
        x[X.f] = self._ports[2].Eval(context)
        if ocp.rotational:
            x[TAU] = self._ports[4].Eval(context)
        refs = self._ports[3].Eval(context).reshape(self.ocp.N + 1, REF.size)
        if self._surface is not None:
            # the parameters are a function of this input alone, so the Context still
            # determines the step
            # (a surface the estimator does not find credible: the measured force held)
            self.ocp.set_surface(self._surface.Eval(context), x[X.p], x[X.f])
        _, new, info = self.controller.control(m, x, refs)
        new = hold_torque(ocp, new, x)
        state.get_mutable_abstract_state(self._mem).set_value(new)
        self._timings.append((context.get_time(), 1e3 * info.t_linearize,
                              1e3 * info.t_condense, 1e3 * info.t_solve, 1e3 * info.t_total,
                              1e3 * info.t_step))

    def _calc_command(self, context, output):
        output.SetFromVector(self.controller.command_at(self.memory(context),
                                                        context.get_time(), self.offset))

    def _calc_status(self, context, output):
        m = self.memory(context)
        output.SetFromVector([m.status, m.qp_status, m.qp_iterations, m.failures, m.inaccurate,
                              m.qp_cond, m.deadline_fallbacks])

    def _calc_prediction(self, context, output):
        X_pred = self.memory(context).X
        pred = np.zeros((self.ocp.N + 1, PREDICTION_WIDTH))
        if X_pred is not None:
            # the robot's 22 and the translational chi (the held torque and the
            # rotational chi of the rotational model are not part of this port)
            pred[:, :X.size] = X_pred[:, :X.size]
            if self.ocp.use_impedance:
                pred[:, X.size:] = X_pred[:, self.ocp.chi][:, :CHI.size]
        output.SetFromVector(pred.ravel())

    def _calc_chi(self, context, output):
        output.SetFromVector(self._chi_now(context)[:CHI.size])

    def _calc_theta(self, context, output):
        chi = self._chi_now(context)
        output.SetFromVector(chi[CHI.size:] if chi.size > CHI.size else np.zeros(6))

    def _chi_now(self, context):
        m = self.memory(context)
        if self.ocp.use_impedance:
            return self.controller.impedance_at(m, context.get_time(), self.offset)
        return np.zeros(CHI.size)


def admittance_matrices(impedance: ImpedanceConfig, rotational: bool = False):
    """Continuous LTI of the admittance filter: chi_dot = A chi + B f,
    y = [delta, delta_dot, delta_ddot] = C chi + D f (eq. 5); with ``rotational``, that of
    the rotational impedance (``impedance.rotational``): torque (E) -> [theta, theta_dot,
    theta_ddot]."""
    if rotational:
        A, B = mass_spring_damper(*impedance.rotational.diagonals())
    else:
        A, B = impedance_matrices(impedance)
    C = np.vstack([np.eye(6), A[3:6]])
    D = np.vstack([np.zeros((6, 3)), B[3:6]])
    return A, B, C, D


def make_admittance_filter(impedance: ImpedanceConfig, period: float | None = None,
                           rotational: bool = False) -> LinearSystem:
    """The admittance filter as a Drake ``LinearSystem``: force (3, W) -> [delta, delta_dot,
    delta_ddot] (9).  With ``period`` it is the exact zero-order-hold discretization
    (the SoTA filter integrated at the controller rate); without, continuous (the ideal
    impedance).  With ``rotational``: the rotational impedance, torque (3, N m, in E) ->
    [theta, theta_dot, theta_ddot] (9, rad, in E)."""
    A, B, C, D = admittance_matrices(impedance, rotational)
    if period is None:
        return LinearSystem(A, B, C, D)
    M = np.zeros((9, 9))
    M[:6, :6], M[:6, 6:] = A, B
    E = scipy.linalg.expm(M * period)
    return LinearSystem(E[:6, :6], E[:6, 6:], C, D, time_period=period)


def _offset_to_reference(N: int) -> np.ndarray:
    """Matrix mapping [delta, delta_dot, delta_ddot] onto p_r, v_r, a_r of every node."""
    G = np.zeros(((N + 1) * REF.size, 9))
    for k in range(N + 1):
        base = k * REF.size
        G[base + REF.p.start:base + REF.p.stop, 0:3] = np.eye(3)
        G[base + REF.v.start:base + REF.v.stop, 3:6] = np.eye(3)
        G[base + REF.a.start:base + REF.a.stop, 6:9] = np.eye(3)
    return G


def rotated_reference(refs: np.ndarray, offset) -> np.ndarray:
    """The reference nodes ``refs`` ((n, 19)) with the rotational offset ``offset`` =
    [theta, theta_dot, theta_ddot] (9, in E) on every node: attitude ``q_r ⊗
    exp(theta / 2)``, angular velocity ``w_r + theta_dot``, acceleration ``w_dot_r +
    theta_ddot`` (the forms of :mod:`apc_drake.nmpc.models.rotational`)."""
    out = np.array(refs, float)
    offset = np.asarray(offset, float)
    out[:, REF.q] = quat_multiply(out[:, REF.q], quat_exp(offset[0:3])[None, :])
    out[:, REF.w] += offset[3:6]
    out[:, REF.w_dot] += offset[6:9]
    return out


class RotationalReferenceOffset(LeafSystem):
    """SoTA's rotational admittance applied to the reference (:func:`rotated_reference`,
    the offset held over the horizon, as the translational offsets are).

    .. pydrake_system::

        name: RotationalReferenceOffset
        input_ports:
        - reference
        - rotational_offset
        output_ports:
        - reference
    """

    def __init__(self, N: int):
        super().__init__()
        self._N = N
        self.DeclareVectorInputPort("reference", (N + 1) * REF.size)
        self.DeclareVectorInputPort("rotational_offset", 9)
        self.DeclareVectorOutputPort("reference", (N + 1) * REF.size, self._calc)

    def _calc(self, context, output):
        refs = self.get_input_port(0).Eval(context).reshape(self._N + 1, REF.size)
        output.SetFromVector(rotated_reference(refs, self.get_input_port(1).Eval(context))
                             .ravel())


class _PredictionWithOffset(LeafSystem):
    """SoTA's prediction port: the tracking prediction (22 wide) with the held filter
    offset [delta, delta_dot] appended to every node, to match PAC's 28-wide rows."""

    def __init__(self, N: int):
        super().__init__()
        self._N = N
        self.DeclareVectorInputPort("tracking_prediction", (N + 1) * PREDICTION_WIDTH)
        self.DeclareVectorInputPort("impedance_state", CHI.size)
        self.DeclareVectorOutputPort("prediction", (N + 1) * PREDICTION_WIDTH, self._calc)

    def _calc(self, context, output):
        pred = np.array(self.get_input_port(0).Eval(context)).reshape(self._N + 1, -1)
        pred[:, X.size:] = self.get_input_port(1).Eval(context)
        output.SetFromVector(pred.ravel())


def make_pac_controller(robot: RobotConfig, nmpc: NmpcConfig, impedance: ImpedanceConfig,
                        offset: float = 0.0) -> NmpcSystem:
    """PAC: the NMPC with the impedance model in its prediction model (one LeafSystem)."""
    system = NmpcSystem(robot, nmpc, impedance, use_impedance=True, offset=offset)
    system.set_name("pac_controller")
    return system


def make_sota_controller(robot: RobotConfig, nmpc: NmpcConfig, impedance: ImpedanceConfig,
                         offset: float = 0.0):
    """SoTA: the admittance filter (discrete ``LinearSystem`` at the controller rate), a
    ``MatrixGain`` + ``Adder`` holding its offsets over the horizon of the reference,
    and the NMPC in tracking mode; one Diagram with PAC's ports."""
    period = 1.0 / nmpc.rate
    builder = DiagramBuilder()
    tracker = builder.AddNamedSystem("tracking_nmpc", NmpcSystem(robot, nmpc, impedance,
                                                                 use_impedance=False,
                                                                 offset=offset))
    N = tracker.ocp.N
    admittance = builder.AddNamedSystem("admittance_filter",
                                        make_admittance_filter(impedance, period))
    to_ref = builder.AddNamedSystem("offset_to_reference", MatrixGain(_offset_to_reference(N)))
    adder = builder.AddNamedSystem("modified_reference", Adder(2, (N + 1) * REF.size))
    split = builder.AddNamedSystem("admittance_split", Demultiplexer([6, 3]))
    pred = builder.AddNamedSystem("prediction_with_offset", _PredictionWithOffset(N))
    builder.ExportInput(tracker.GetInputPort("estimated_state"), "estimated_state")
    builder.ExportInput(tracker.GetInputPort("thrust"), "thrust")
    force_in = builder.ExportInput(admittance.get_input_port(), "contact_force")
    builder.ConnectInput(force_in, tracker.GetInputPort("contact_force"))
    builder.ExportInput(adder.get_input_port(0), "reference")
    if tracker.ocp.uses_surface:
        builder.ExportInput(tracker.GetInputPort("surface"), "surface")
    builder.Connect(admittance.get_output_port(), to_ref.get_input_port())
    builder.Connect(to_ref.get_output_port(), adder.get_input_port(1))
    if impedance.rotational.enabled:
        rot = builder.AddNamedSystem("rotational_admittance_filter", make_admittance_filter(
            impedance, period, rotational=True))
        rotate = builder.AddNamedSystem("rotated_reference", RotationalReferenceOffset(N))
        builder.Connect(adder.get_output_port(), rotate.get_input_port(0))
        builder.Connect(rot.get_output_port(), rotate.get_input_port(1))
        builder.Connect(rotate.get_output_port(), tracker.GetInputPort("reference"))
        torque_in = builder.ExportInput(rot.get_input_port(), "contact_torque")
        builder.ConnectInput(torque_in, tracker.GetInputPort("contact_torque"))
        rot_split = builder.AddNamedSystem("rotational_admittance_split",
                                           Demultiplexer([6, 3]))
        builder.Connect(rot.get_output_port(), rot_split.get_input_port())
        theta_out = rot_split.get_output_port(0)
    else:
        builder.Connect(adder.get_output_port(), tracker.GetInputPort("reference"))
        builder.ExportInput(tracker.GetInputPort("contact_torque"), "contact_torque")
        theta_out = tracker.GetOutputPort("rotational_impedance_state")
    builder.Connect(admittance.get_output_port(), split.get_input_port())
    builder.Connect(tracker.GetOutputPort("prediction"), pred.get_input_port(0))
    builder.Connect(split.get_output_port(0), pred.get_input_port(1))
    builder.ExportOutput(tracker.GetOutputPort("thrust_rate_command"), "thrust_rate_command")
    builder.ExportOutput(pred.get_output_port(), "prediction")
    builder.ExportOutput(tracker.GetOutputPort("solver_status"), "solver_status")
    builder.ExportOutput(split.get_output_port(0), "impedance_state")
    builder.ExportOutput(theta_out, "rotational_impedance_state")
    diagram = builder.Build()
    diagram.set_name("sota_controller")
    return diagram


CONTROLLER_FACTORIES = {"pac": make_pac_controller, "sota": make_sota_controller}
"""Controller blocks by name; every one has the ports of the module docstring."""


def make_controller(kind: str, robot: RobotConfig, nmpc: NmpcConfig,
                    impedance: ImpedanceConfig, offset: float = 0.0):
    """The controller block ``kind`` ("pac" or "sota"), built from its config sections;
    its periodic updates run at ``nmpc.rate`` starting at ``offset`` seconds."""
    if kind not in CONTROLLER_FACTORIES:
        raise ValueError(f"controller: no controller block named {kind!r}; choose one of "
                         f"{sorted(CONTROLLER_FACTORIES)}")
    return CONTROLLER_FACTORIES[kind](robot, nmpc, impedance, offset)


def nmpc_systems(controller) -> list[NmpcSystem]:
    """The :class:`NmpcSystem` blocks inside a controller block (PAC: itself; SoTA: its
    tracking NMPC)."""
    if isinstance(controller, NmpcSystem):
        return [controller]
    return [s for s in controller.GetSystems() if isinstance(s, NmpcSystem)]

"""The two controllers as Drake blocks with identical ports.

Both present, from the outside:

.. pydrake_system::

    name: controller (PAC or SoTA)
    input_ports:
    - estimated_state
    - thrust
    - contact_force
    - reference
    output_ports:
    - thrust_rate_command
    - prediction
    - solver_status
    - impedance_state

* ``estimated_state`` (13): [p_WE (m), v_WE (m/s), q_WB (w first), w_WB_B (rad/s)].
* ``thrust`` (6, N): the rotor thrusts (actuator state).
* ``contact_force`` (3, N): f_c, the force on the end effector, in W.
* ``reference`` ((N+1) x 19, row-major): the motion reference at the shooting nodes,
  rows [p_r, v_r, a_r, q_r, w_r, w_dot_r] (see :class:`apc_drake.nmpc.ocp.REF`).
* ``thrust_rate_command`` (6, N/s), held between the 250 Hz updates.
* ``prediction`` ((N+1) x nx): the NMPC's predicted state trajectory (PAC: nx = 28 with
  chi; SoTA: nx = 22 plus the held filter offset appended so both are 28 wide).
* ``solver_status`` (see :data:`SOLVER_STATUS_FIELDS`).
* ``impedance_state`` (6): [delta, delta_dot] the controller uses at the current time
  (PAC: its last chi_0 propagated to now with the held force, which is exactly the chi_0
  of its next update; SoTA: the admittance filter's state).

PAC (:class:`NmpcSystem` with the impedance model) is one LeafSystem.  SoTA
(:func:`make_controller` with ``"sota"``) is a Diagram: the admittance filter (a Drake
discrete ``LinearSystem`` from force to [delta, delta_dot, delta_ddot]), a
``MatrixGain`` + ``Adder`` that add the offsets to every node of the reference (held
constant over the horizon), and :class:`NmpcSystem` in tracking mode.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import Adder, Demultiplexer, LinearSystem, MatrixGain

from apc_drake.config import Scenario
from apc_drake.hexarotor.model import CHI, X, ModelParams, impedance_matrices
from apc_drake.nmpc.ocp import REF, OcpModel
from apc_drake.nmpc.rti import NmpcController

ESTIMATED_STATE_SIZE = 13
SOLVER_STATUS_FIELDS = ("status", "qp_status", "qp_iterations", "failures", "inaccurate",
                        "linearize_ms", "condense_ms", "qp_ms", "total_ms")
"""Entries of the ``solver_status`` port.  ``status``: 0 ok, 1 QP failed (fallback to the
shifted previous solution), 2 invalid input, 3 inaccurate QP (applied, counted);
``qp_status``: the :class:`apc_drake.nmpc.qp.QpStatus` of the step's QP (0 exact
unconstrained, 1 constrained and KKT-verified, 2 inaccurate, 3 iteration limit,
4 infeasible, 5 not convex, 6 non-finite; -1 no QP); ``failures`` and ``inaccurate`` are
running counts."""
PREDICTION_WIDTH = X.size + CHI.size


class NmpcSystem(LeafSystem):
    """The RTI NMPC as a periodic discrete block (PAC with ``use_impedance``, else tracking).

    All the controller's memory (warm start, chi_0, failure counters) is discrete state,
    so a context fully determines the controller.  See the module docstring for ports.
    """

    def __init__(self, scenario: Scenario, use_impedance: bool, offset: float = 0.0):
        super().__init__()
        self.ocp = OcpModel(scenario.robot, scenario.nmpc, scenario.impedance, use_impedance)
        self.period = 1.0 / scenario.nmpc.rate
        self.offset = float(offset)
        self.controller = NmpcController(self.ocp, self.period)
        N = self.ocp.N
        self._ref_size = (N + 1) * REF.size
        self.DeclareVectorInputPort("estimated_state", ESTIMATED_STATE_SIZE)
        self.DeclareVectorInputPort("thrust", 6)
        self.DeclareVectorInputPort("contact_force", 3)
        self.DeclareVectorInputPort("reference", self._ref_size)
        self._cmd = self.DeclareDiscreteState(6)
        self._mem = self.DeclareDiscreteState(self.controller.get_memory())
        self._status = self.DeclareDiscreteState(len(SOLVER_STATUS_FIELDS))
        self.DeclarePeriodicDiscreteUpdateEvent(self.period, float(offset), self._update)
        self.DeclareStateOutputPort("thrust_rate_command", self._cmd)
        self.DeclareVectorOutputPort("prediction", (N + 1) * PREDICTION_WIDTH,
                                     self._calc_prediction,
                                     prerequisites_of_calc={self.discrete_state_ticket(self._mem)})
        self.DeclareStateOutputPort("solver_status", self._status)
        self.DeclareVectorOutputPort("impedance_state", CHI.size, self._calc_chi,
                                     prerequisites_of_calc={self.discrete_state_ticket(self._mem)})

    def _update(self, context, discrete_state):
        ctl = self.controller
        ctl.set_memory(context.get_discrete_state(self._mem).value())
        est = self.get_input_port(0).Eval(context)
        x = np.empty(X.size)
        x[:X.gamma.start] = est
        x[X.gamma] = self.get_input_port(1).Eval(context)
        x[X.f] = self.get_input_port(2).Eval(context)
        refs = np.asarray(self.get_input_port(3).Eval(context)).reshape(self.ocp.N + 1, REF.size)
        u, info = ctl.control(x, refs)
        discrete_state.get_mutable_vector(self._cmd).SetFromVector(u)
        discrete_state.get_mutable_vector(self._mem).SetFromVector(ctl.get_memory())
        discrete_state.get_mutable_vector(self._status).SetFromVector(
            [info.status, info.qp_status, info.qp_iterations, info.failures, info.inaccurate,
             1e3 * info.t_linearize, 1e3 * info.t_condense, 1e3 * info.t_solve,
             1e3 * info.t_total])

    def _calc_prediction(self, context, output):
        X_pred = self.controller.memory_trajectory(context.get_discrete_state(self._mem).value())
        pred = np.zeros((self.ocp.N + 1, PREDICTION_WIDTH))
        if X_pred is not None:
            pred[:, :self.ocp.nx] = X_pred
        output.SetFromVector(pred.ravel())

    def _calc_chi(self, context, output):
        m = context.get_discrete_state(self._mem).value()
        if self.ocp.use_impedance:
            output.SetFromVector(self.controller.memory_impedance_at(m, context.get_time(),
                                                                     self.offset))
        else:
            output.SetFromVector(self.controller.memory_chi(m))


def admittance_matrices(scenario: Scenario):
    """Continuous LTI of the admittance filter: chi_dot = A chi + B f,
    y = [delta, delta_dot, delta_ddot] = C chi + D f (eq. 5)."""
    P = ModelParams.from_config(scenario.robot, scenario.impedance)
    A, B = impedance_matrices(P)
    C = np.vstack([np.eye(6), A[3:6]])
    D = np.vstack([np.zeros((6, 3)), B[3:6]])
    return A, B, C, D


def make_admittance_filter(scenario: Scenario, period: float | None = None) -> LinearSystem:
    """The admittance filter as a Drake ``LinearSystem``: force (3, W) -> [delta, delta_dot,
    delta_ddot] (9).  With ``period`` it is the exact zero-order-hold discretization
    (the SoTA filter integrated at the controller rate); without, continuous (the ideal
    impedance)."""
    A, B, C, D = admittance_matrices(scenario)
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


def make_controller(scenario: Scenario, name: str | None = None, offset: float = 0.0):
    """The controller block named by ``scenario.controller`` ("pac" or "sota"); its
    periodic updates run at ``nmpc.rate`` starting at ``offset`` seconds."""
    kind = name or scenario.controller
    if kind == "pac":
        system = NmpcSystem(scenario, use_impedance=True, offset=offset)
        system.set_name("pac_controller")
        return system
    if kind != "sota":
        raise ValueError(f"controller: no controller block named {kind!r} (pac, sota)")
    period = 1.0 / scenario.nmpc.rate
    builder = DiagramBuilder()
    nmpc = builder.AddNamedSystem("tracking_nmpc", NmpcSystem(scenario, use_impedance=False,
                                                              offset=offset))
    N = nmpc.ocp.N
    admittance = builder.AddNamedSystem("admittance_filter",
                                        make_admittance_filter(scenario, period))
    to_ref = builder.AddNamedSystem("offset_to_reference", MatrixGain(_offset_to_reference(N)))
    adder = builder.AddNamedSystem("modified_reference", Adder(2, (N + 1) * REF.size))
    split = builder.AddNamedSystem("admittance_split", Demultiplexer([6, 3]))
    pred = builder.AddNamedSystem("prediction_with_offset", _PredictionWithOffset(N))
    builder.ExportInput(nmpc.GetInputPort("estimated_state"), "estimated_state")
    builder.ExportInput(nmpc.GetInputPort("thrust"), "thrust")
    force_in = builder.ExportInput(admittance.get_input_port(), "contact_force")
    builder.ConnectInput(force_in, nmpc.GetInputPort("contact_force"))
    builder.ExportInput(adder.get_input_port(0), "reference")
    builder.Connect(admittance.get_output_port(), to_ref.get_input_port())
    builder.Connect(to_ref.get_output_port(), adder.get_input_port(1))
    builder.Connect(adder.get_output_port(), nmpc.GetInputPort("reference"))
    builder.Connect(admittance.get_output_port(), split.get_input_port())
    builder.Connect(nmpc.GetOutputPort("prediction"), pred.get_input_port(0))
    builder.Connect(split.get_output_port(0), pred.get_input_port(1))
    builder.ExportOutput(nmpc.GetOutputPort("thrust_rate_command"), "thrust_rate_command")
    builder.ExportOutput(pred.get_output_port(), "prediction")
    builder.ExportOutput(nmpc.GetOutputPort("solver_status"), "solver_status")
    builder.ExportOutput(split.get_output_port(0), "impedance_state")
    diagram = builder.Build()
    diagram.set_name("sota_controller")
    return diagram

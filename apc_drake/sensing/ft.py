"""The 6-axis force/torque sensor and the force path that turns its reading into the
contact force the controllers use.

The *sensor* (:func:`make_ft_sensor`) models only the sensor: it samples the
``ft_sensor`` joint reaction (the wrench of the body on the tool tip at E, in E) at
``ft.rate`` and adds Gaussian noise; its output is the raw noisy wrench in its own frame.

The *force path* (on the estimation side, inside the station) filters that wrench with
the 2nd-order Butterworth low-pass (:func:`make_butterworth`, a discrete Drake
``LinearSystem`` at the sensor rate), then :class:`ForcePath` removes the tool tip's
weight with the *estimated* attitude, applies the deadband per sensor axis and rotates
the result to W: ``f_c = R_WB dead(-F_E - m_tip R_WB' g_W)``, the environment's force on
the tip (quasi-static; E is aligned with B).  Its second output is the environment's
torque on the tip about E, kept in the tool frame E (the frame the rotational impedance
is defined in, see :class:`apc_drake.config.RotationalImpedanceConfig`):
``tau_E = dead_tau(-T_E - c_E x m_tip R_WB' g_W)``, the moment of the tip's weight about
E (its centre of mass at ``c_E`` = ``ft.tool_com``) removed, with its own deadband
``ft.torque_deadband``.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.signal
from pydrake.common import RandomDistribution
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import (Adder, DiscreteTimeDelay, LinearSystem, MatrixGain,
                                        RandomSource, ZeroOrderHold)

from apc_drake.config import GRAVITY, FtConfig
from apc_drake.hexarotor.rotation import rotation_matrix_one
from apc_drake.hexarotor.tool import ESTIMATED_STATE_SIZE


def make_ft_sensor(ft: FtConfig) -> "Diagram":
    """The FT sensor: input ``wrench`` (6, [torque; force] of the joint reaction in E),
    output ``wrench`` (6, sampled at ``ft.rate`` with noise ``torque_noise``,
    ``force_noise`` per axis, held between samples, ``ft.latency`` late: a Drake
    ``DiscreteTimeDelay`` of whole sample periods, zero before its first sample)."""
    period = 1.0 / ft.rate
    builder = DiagramBuilder()
    steps = int(round(ft.latency * ft.rate))
    if steps > 0:       # a delay line samples and holds by itself (a ZOH before it would
        # add one more period: both update at the same instants)
        sample = builder.AddNamedSystem("sample_with_latency",
                                        DiscreteTimeDelay(period, steps, 6))
    else:
        sample = builder.AddNamedSystem("sample", ZeroOrderHold(period, 6))
    builder.ExportInput(sample.get_input_port(), "wrench")
    noise = builder.AddNamedSystem("noise", RandomSource(RandomDistribution.kGaussian, 6, period))
    std = builder.AddNamedSystem("noise_std", MatrixGain(np.diag(
        np.r_[np.full(3, ft.torque_noise), np.full(3, ft.force_noise)])))
    builder.Connect(noise.get_output_port(), std.get_input_port())
    out = builder.AddNamedSystem("reading", Adder(2, 6))
    builder.Connect(sample.get_output_port(), out.get_input_port(0))
    builder.Connect(std.get_output_port(), out.get_input_port(1))
    builder.ExportOutput(out.get_output_port(), "wrench")
    diagram = builder.Build()
    diagram.set_name("ft_sensor")
    return diagram


def butterworth_state_space(ft: FtConfig):
    """Discrete state-space (A, B, C, D) of the Butterworth low-pass for one channel."""
    b, a = scipy.signal.butter(ft.order, ft.cutoff, btype="low", fs=ft.rate)
    # tf2ss is pure polynomial algebra: b(z)/a(z) = C (zI - A)^-1 B + D
    return scipy.signal.tf2ss(b, a)


def force_path_delay(ft: FtConfig) -> float:
    """The delay of the force path at low frequency (s): the Butterworth filter's group
    delay at DC plus ``ft.latency``; what a slowly varying force lags the motion by."""
    b, a = scipy.signal.butter(ft.order, ft.cutoff, btype="low", fs=ft.rate)
    _, samples = scipy.signal.group_delay((b, a), w=[1e-6], fs=ft.rate)
    return float(samples[0]) / ft.rate + ft.latency


def make_butterworth(ft: FtConfig, channels: int = 6) -> LinearSystem:
    """The Butterworth low-pass of every channel as one discrete Drake ``LinearSystem``
    at the sensor rate (coefficients from ``scipy.signal.butter``)."""
    A, B, C, D = butterworth_state_space(ft)
    I = np.eye(channels)
    return LinearSystem(np.kron(I, A), np.kron(I, B), np.kron(I, C), np.kron(I, D),
                        time_period=1.0 / ft.rate)


def deadband(u, width: float, mode: str) -> np.ndarray:
    """Per-axis deadband (see :class:`apc_drake.config.FtConfig`): ``hard`` keeps values
    beyond ``width`` unchanged, ``shifted`` moves them towards zero by ``width``."""
    u = np.asarray(u, float)
    if mode == "hard":
        return u * (np.abs(u) > width)
    if mode == "shifted":
        return np.sign(u) * np.maximum(np.abs(u) - width, 0.0)
    raise ValueError(f"deadband mode must be hard or shifted, got {mode!r}")


class ForcePath(LeafSystem):
    """Filtered FT wrench + estimated attitude -> the contact force on the tool tip in W.

    .. pydrake_system::

        name: ForcePath
        input_ports:
        - filtered_wrench
        - estimated_state
        output_ports:
        - measured_force
        - measured_torque

    ``filtered_wrench`` (6, [torque; force] in E); ``estimated_state`` (13, the
    estimator's ``[p_WE, v_WE, q_WB, w_B]``); ``measured_force`` (3, N, in W),
    ``measured_torque`` (3, N m, in E), see the module docstring.  A non-finite wrench or attitude gives zero force (no contact
    information; the controller's own input check then sees finite values).  Direct
    feedthrough: evaluated when the controller or a logger reads it.
    """

    def __init__(self, ft: FtConfig):
        super().__init__()
        self.width, self.mode = float(ft.deadband), ft.deadband_mode
        deadband(0.0, self.width, self.mode)          # validates the mode
        self.m_tip = float(ft.tool_mass)
        self.torque_width = float(ft.torque_deadband)
        self.c_E = np.asarray(ft.tool_com, float)
        self._wrench_port = self.DeclareVectorInputPort("filtered_wrench", 6)
        self._state_port = self.DeclareVectorInputPort("estimated_state", ESTIMATED_STATE_SIZE)
        self.DeclareVectorOutputPort("measured_force", 3, self._calc)
        self.DeclareVectorOutputPort("measured_torque", 3, self._calc_torque)

    def force(self, wrench, q_WB) -> np.ndarray | None:
        """The contact force in W from one filtered wrench and attitude; None when either
        is not finite (or the attitude is far from a unit quaternion)."""
        F = np.asarray(wrench, float)[3:6]
        q = np.asarray(q_WB, float)
        qq = float(q @ q)
        if not (qq > 0.25 and np.isfinite(F).all() and math.isfinite(qq)):  # NaN fails too
            return None
        R = rotation_matrix_one(q / math.sqrt(qq))
        # the tip's weight in E is R' [0, 0, -m g] = -m g R[2]: remove it from the reading
        f_E = (self.m_tip * GRAVITY) * R[2] - F   # the environment's force on the tip, in E
        return R @ deadband(f_E, self.width, self.mode)

    def torque(self, wrench, q_WB) -> np.ndarray | None:
        """The environment's torque on the tip about E, in E, from one filtered wrench and
        attitude; None when either is not finite."""
        T = np.asarray(wrench, float)[0:3]
        q = np.asarray(q_WB, float)
        qq = float(q @ q)
        if not (qq > 0.25 and np.isfinite(T).all() and math.isfinite(qq)):
            return None
        R = rotation_matrix_one(q / math.sqrt(qq))
        # statics of the tip about E: T_E + tau_E + c_E x (m R' g_W) = 0, R' g_W = -g R[2]
        weight_E = -(self.m_tip * GRAVITY) * R[2]
        tau_E = -T - np.cross(self.c_E, weight_E)
        return deadband(tau_E, self.torque_width, self.mode)

    def _calc(self, context, output):
        f = self.force(self._wrench_port.Eval(context), self._state_port.Eval(context)[6:10])
        output.SetFromVector(_ZERO3 if f is None else f)

    def _calc_torque(self, context, output):
        tau = self.torque(self._wrench_port.Eval(context),
                          self._state_port.Eval(context)[6:10])
        output.SetFromVector(_ZERO3 if tau is None else tau)


_ZERO3 = np.zeros(3)

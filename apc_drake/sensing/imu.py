"""The IMU: Drake's ideal Gyroscope and Accelerometer with white noise and drifting
biases, all from Drake primitives (no Python in the loop).

.. pydrake_system::

    name: imu
    input_ports:
    - body_poses
    - body_spatial_velocities
    - body_spatial_accelerations
    output_ports:
    - measurement
    - bias

``measurement`` (6) = [gyro w_B + b_g + n_g (rad/s); accelerometer f_B + b_a + n_a (m/s^2)],
sampled at ``imu.rate`` and held between samples (a ``ZeroOrderHold``).  White noise
has the standard deviation ``density * sqrt(rate)`` per sample; each bias starts at a
draw with standard deviation ``*_bias_initial`` and does a random walk with increments
of standard deviation ``*_bias_random_walk * sqrt(1 / rate)`` per sample (a discrete
``LinearSystem`` integrating Gaussian samples).  ``bias`` (6) is the true bias, for the
estimator's metrics.  All noise comes from ``RandomSource`` blocks, so it is part of the
Context's random state (``SetRandomContext``).  With ``imu.faults`` windows a
:class:`SensorFaults` block makes the measurement NaN inside them.
"""

from __future__ import annotations

import math

import numpy as np
from pydrake.common import RandomDistribution
from pydrake.math import RigidTransform
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import (Adder, LinearSystem, MatrixGain, Multiplexer,
                                        RandomSource, ZeroOrderHold)
from pydrake.systems.sensors import Accelerometer, Gyroscope

from apc_drake.config import ImuConfig

CONSTANT = 1e9
"""Sampling interval (s) of a RandomSource meant to draw once (initial biases)."""


class SensorFaults(LeafSystem):
    """Passes a sampled signal through, or NaN in every entry inside the fault windows
    ``[start, end)`` (s): a failed sensor or link.  Added only when windows are given.

    .. pydrake_system::

        name: SensorFaults
        input_ports:
        - u
        output_ports:
        - y
    """

    def __init__(self, size: int, windows):
        super().__init__()
        self._windows = [(float(a), float(b)) for a, b in windows]
        self._nan = np.full(size, np.nan)
        self._u = self.DeclareVectorInputPort("u", size)
        self.DeclareVectorOutputPort("y", size, self._calc)

    def _calc(self, context, output):
        t = context.get_time()
        if any(a <= t < b for a, b in self._windows):
            output.SetFromVector(self._nan)
        else:
            output.SetFromVector(self._u.Eval(context))


def make_imu(imu: ImuConfig, body, gravity_W) -> "Diagram":
    """The IMU of ``body`` (a MultibodyPlant ``RigidBody``, sensor frame = body frame)."""
    period = 1.0 / imu.rate
    builder = DiagramBuilder()
    gyro = builder.AddNamedSystem("gyroscope", Gyroscope(body, RigidTransform()))
    accel = builder.AddNamedSystem("accelerometer", Accelerometer(
        body, RigidTransform(), np.asarray(gravity_W, float)))
    poses = builder.ExportInput(gyro.get_body_poses_input_port(), "body_poses")
    builder.ConnectInput(poses, accel.get_body_poses_input_port())
    vels = builder.ExportInput(gyro.get_body_velocities_input_port(), "body_spatial_velocities")
    builder.ConnectInput(vels, accel.get_body_velocities_input_port())
    builder.ExportInput(accel.get_body_accelerations_input_port(), "body_spatial_accelerations")
    ideal = builder.AddNamedSystem("ideal", Multiplexer([3, 3]))
    builder.Connect(gyro.get_measurement_output_port(), ideal.get_input_port(0))
    builder.Connect(accel.get_measurement_output_port(), ideal.get_input_port(1))
    sample = builder.AddNamedSystem("sample", ZeroOrderHold(period, 6))
    builder.Connect(ideal.get_output_port(), sample.get_input_port())
    # white noise
    white = builder.AddNamedSystem("white_noise", RandomSource(
        RandomDistribution.kGaussian, 6, period))
    std_white = np.r_[np.full(3, imu.gyro_noise_density), np.full(3, imu.accel_noise_density)]
    white_gain = builder.AddNamedSystem("white_noise_std", MatrixGain(
        np.diag(std_white * math.sqrt(imu.rate))))
    builder.Connect(white.get_output_port(), white_gain.get_input_port())
    # bias: initial draw + random walk
    walk = builder.AddNamedSystem("bias_walk_noise", RandomSource(
        RandomDistribution.kGaussian, 6, period))
    std_walk = np.r_[np.full(3, imu.gyro_bias_random_walk),
                     np.full(3, imu.accel_bias_random_walk)] * math.sqrt(period)
    integrator = builder.AddNamedSystem("bias_walk", LinearSystem(
        np.eye(6), np.diag(std_walk), np.eye(6), np.zeros((6, 6)), time_period=period))
    builder.Connect(walk.get_output_port(), integrator.get_input_port())
    initial = builder.AddNamedSystem("bias_initial_draw", RandomSource(
        RandomDistribution.kGaussian, 6, CONSTANT))
    std0 = np.r_[np.full(3, imu.gyro_bias_initial), np.full(3, imu.accel_bias_initial)]
    initial_gain = builder.AddNamedSystem("bias_initial_std", MatrixGain(np.diag(std0)))
    builder.Connect(initial.get_output_port(), initial_gain.get_input_port())
    bias = builder.AddNamedSystem("bias", Adder(2, 6))
    builder.Connect(initial_gain.get_output_port(), bias.get_input_port(0))
    builder.Connect(integrator.get_output_port(), bias.get_input_port(1))
    # the bias is sampled like the signal: held over each IMU period
    bias_sample = builder.AddNamedSystem("bias_sample", ZeroOrderHold(period, 6))
    builder.Connect(bias.get_output_port(), bias_sample.get_input_port())
    out = builder.AddNamedSystem("measurement", Adder(3, 6))
    builder.Connect(sample.get_output_port(), out.get_input_port(0))
    builder.Connect(bias_sample.get_output_port(), out.get_input_port(1))
    builder.Connect(white_gain.get_output_port(), out.get_input_port(2))
    measured = out.get_output_port()
    if imu.faults:
        faults = builder.AddNamedSystem("faults", SensorFaults(6, imu.faults))
        builder.Connect(measured, faults.get_input_port())
        measured = faults.get_output_port()
    builder.ExportOutput(measured, "measurement")
    builder.ExportOutput(bias_sample.get_output_port(), "bias")
    diagram = builder.Build()
    diagram.set_name("imu")
    return diagram

"""Sensor models, the UKF block and the force/torque signal chain, as Drake systems.

Every sampled block owns its rate (a periodic discrete update) and its discrete state.
Noise for sample k of a stream is a pure function of ``(seed, stream, k)`` (see
:func:`standard_normal`), so a run is reproducible and a context, which holds k, fully
determines the noise to come.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import scipy.signal
from pydrake.systems.framework import LeafSystem
from pydrake.systems.primitives import LinearSystem

from apc_drake.config import GRAVITY, FtConfig, ImuConfig, MocapConfig, RobotConfig, UkfConfig
from apc_drake.hexarotor.model import quat_multiply, rotation_matrix
from apc_drake.sensing.ukf import NE, Ukf, quat_exp

ESTIMATOR_STATUS_FIELDS = ("imu_samples", "imu_rejected", "mocap_updates", "mocap_rejected")


def _rng(seed: int, stream: int, index: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64([int(seed), int(stream), int(index)]))


_BLOCK = 1024


@functools.lru_cache(maxsize=16)
def _noise_block(seed: int, stream: int, block: int, width: int) -> np.ndarray:
    return _rng(seed, stream, block).standard_normal((_BLOCK, width))


def standard_normal(seed: int, stream: int, index: int, width: int) -> np.ndarray:
    """Standard normal draws for sample ``index`` of a stream: a pure function of its
    arguments (memoized in blocks of 1024 samples), so noise depends only on the seed
    and the sample count kept in each block's discrete state."""
    return _noise_block(int(seed), int(stream), int(index) // _BLOCK, width)[int(index) % _BLOCK]


class ImuModel(LeafSystem):
    """Noise and drifting biases on Drake's ideal ``Gyroscope`` and ``Accelerometer``.

    .. pydrake_system::

        name: ImuModel
        input_ports:
        - gyro_ideal
        - accel_ideal
        output_ports:
        - samples

    Sampled at ``imu.rate``: ``gyro = w_B + b_g + n_g``, ``accel = f_B + b_a + n_a`` with
    white noise of the configured densities (std = density * sqrt(rate)) and biases
    doing random walks.  ``samples`` holds the last ``buffer`` samples as rows
    ``[t, gyro (3), accel (3)]`` (oldest first; t = -1 marks an empty slot), so a slower
    estimator can consume every sample.
    """

    STREAM = 1

    def __init__(self, imu: ImuConfig, seed: int, buffer: int):
        super().__init__()
        self.cfg, self.seed, self.buffer = imu, int(seed), int(buffer)
        self.period = 1.0 / imu.rate
        rng = _rng(seed, self.STREAM, 2**40)
        bias0 = np.r_[rng.normal(0.0, imu.gyro_bias_initial, 3),
                      rng.normal(0.0, imu.accel_bias_initial, 3)]
        self.DeclareVectorInputPort("gyro_ideal", 3)
        self.DeclareVectorInputPort("accel_ideal", 3)
        empty = np.zeros((self.buffer, 7))
        empty[:, 0] = -1.0
        self._samples = self.DeclareDiscreteState(empty.ravel())
        self._bias = self.DeclareDiscreteState(bias0)
        self._count = self.DeclareDiscreteState(1)
        self.DeclarePeriodicDiscreteUpdateEvent(self.period, 0.0, self._update)
        self.DeclareStateOutputPort("samples", self._samples)
        self.DeclareStateOutputPort("bias", self._bias)

    def _update(self, context, state):
        k = int(context.get_discrete_state(self._count).get_value()[0])
        n = standard_normal(self.seed, self.STREAM, k, 12)
        c = self.cfg
        bias = context.get_discrete_state(self._bias).get_value().copy()
        rate = c.rate
        bias[:3] += c.gyro_bias_random_walk * math.sqrt(self.period) * n[0:3]
        bias[3:] += c.accel_bias_random_walk * math.sqrt(self.period) * n[3:6]
        gyro = (self.get_input_port(0).Eval(context) + bias[:3]
                + c.gyro_noise_density * math.sqrt(rate) * n[6:9])
        accel = (self.get_input_port(1).Eval(context) + bias[3:]
                 + c.accel_noise_density * math.sqrt(rate) * n[9:12])
        rows = context.get_discrete_state(self._samples).get_value().reshape(self.buffer, 7)
        rows = np.vstack([rows[1:], np.r_[context.get_time(), gyro, accel]])
        state.get_mutable_vector(self._samples).SetFromVector(rows.ravel())
        state.get_mutable_vector(self._bias).SetFromVector(bias)
        state.get_mutable_vector(self._count).SetFromVector([k + 1])


class MocapModel(LeafSystem):
    """Motion capture of the body pose, with noise, latency and dropouts.

    .. pydrake_system::

        name: MocapModel
        input_ports:
        - plant_state
        output_ports:
        - sample

    Every 1/rate s a sample ``[t_taken, p_WB (3), q_WB (4)]`` is taken (none inside a
    dropout window) and delivered ``latency`` s later; ``sample`` holds the latest
    delivered one (``t_taken = -1`` before the first).
    """

    STREAM = 2

    def __init__(self, mocap: MocapConfig, seed: int):
        super().__init__()
        self.cfg, self.seed = mocap, int(seed)
        self.period = 1.0 / mocap.rate
        self.pending = int(math.ceil(mocap.latency / self.period)) + 1
        self.DeclareVectorInputPort("plant_state", 13)
        init = np.zeros((self.pending + 1, 8))
        init[:, 0] = -1.0
        # row 0: delivered sample; rows 1..: pending samples, oldest first
        self._buf = self.DeclareDiscreteState(init.ravel())
        self._count = self.DeclareDiscreteState(1)
        self.DeclarePeriodicDiscreteUpdateEvent(self.period, 0.0, self._update)
        self.DeclareVectorOutputPort("sample", 8, self._calc,
                                     prerequisites_of_calc={self.discrete_state_ticket(self._buf)})

    def _in_dropout(self, t: float) -> bool:
        return any(a <= t < b for a, b in self.cfg.dropouts)

    def _update(self, context, state):
        t = context.get_time()
        k = int(context.get_discrete_state(self._count).get_value()[0])
        rows = context.get_discrete_state(self._buf).get_value().reshape(-1, 8).copy()
        if not self._in_dropout(t):
            n = standard_normal(self.seed, self.STREAM, k, 6)
            x = self.get_input_port(0).Eval(context)
            q = np.asarray(x[0:4]) / np.linalg.norm(x[0:4])
            p = np.asarray(x[4:7]) + self.cfg.position_noise * n[0:3]
            dq = quat_exp(np.deg2rad(self.cfg.attitude_noise) * n[3:6])
            q = quat_multiply(q, dq)
            pend = rows[1:]
            rows[1:] = np.vstack([pend[1:], np.r_[t, p, q]])
        # deliver the newest pending sample that is old enough
        ready = [r for r in rows[1:] if r[0] >= 0.0 and r[0] <= t - self.cfg.latency + 1e-12]
        if ready:
            newest = max(ready, key=lambda r: r[0])
            if newest[0] > rows[0, 0]:
                rows[0] = newest
        state.get_mutable_vector(self._buf).SetFromVector(rows.ravel())
        state.get_mutable_vector(self._count).SetFromVector([k + 1])

    def _calc(self, context, output):
        output.SetFromVector(context.get_discrete_state(self._buf).get_value()[:8])


class UkfEstimator(LeafSystem):
    """The UKF of :mod:`apc_drake.sensing.ukf` at ``ukf.rate``.

    .. pydrake_system::

        name: UkfEstimator
        input_ports:
        - imu_samples
        - mocap_sample
        output_ports:
        - estimated_state
        - covariance
        - estimator_status
        - body_state
        - estimate_time

    Each update takes the new IMU samples and the new mocap sample in time order: the
    filter is propagated with the held IMU reading (zero-order hold) up to each event,
    a mocap sample is fused at its own time stamp (or at once if the filter is already
    past it, as with latency), and at the end the filter is propagated to the current
    time, so the estimate refers to now.  Non-finite IMU samples are skipped (the
    previous reading is held); non-finite or outlying mocap samples are rejected.  Outputs: ``estimated_state`` (13)
    [p_WE, v_WE, q_WB, w_B] from the body estimate and the tool offset, with w_B the last
    gyro sample minus the estimated bias; ``covariance`` (15x15, row-major, error state
    [dp, dv, dtheta, db_g, db_a] of the body); ``estimator_status``
    (:data:`ESTIMATOR_STATUS_FIELDS`, running counts); ``body_state`` (16) the nominal
    state [p_WB, v_WB, q_WB, b_g, b_a]; ``estimate_time`` (1) the time the estimate
    refers to (the time of the last update).
    """

    def __init__(self, ukf: UkfConfig, imu: ImuConfig, mocap: MocapConfig, robot: RobotConfig,
                 x0: np.ndarray, imu_buffer: int):
        super().__init__()
        self.filter = Ukf(ukf, imu, mocap, x0)
        self.o_BE = np.asarray(robot.tool_offset, float)
        self.period = 1.0 / ukf.rate
        self.imu_buffer = int(imu_buffer)
        self.DeclareVectorInputPort("imu_samples", 7 * self.imu_buffer)
        self.DeclareVectorInputPort("mocap_sample", 8)
        self._x = self.DeclareDiscreteState(self.filter.x)
        self._P = self.DeclareDiscreteState(self.filter.P.ravel())
        # [time of the filter state, of the last IMU sample, of the last mocap sample,
        #  the held IMU reading: gyro (3), specific force (3)]; until the first sample
        # the reading is that of hover at rest
        self._aux = self.DeclareDiscreteState(np.r_[0.0, -1.0, -1.0, np.zeros(3),
                                                    0.0, 0.0, GRAVITY])
        self._stats = self.DeclareDiscreteState(len(ESTIMATOR_STATUS_FIELDS))
        self.DeclarePeriodicDiscreteUpdateEvent(self.period, 0.0, self._update)
        deps = {self.discrete_state_ticket(self._x), self.discrete_state_ticket(self._aux)}
        self.DeclareVectorOutputPort("estimated_state", 13, self._calc_estimate,
                                     prerequisites_of_calc=deps)
        self.DeclareStateOutputPort("covariance", self._P)
        self.DeclareStateOutputPort("estimator_status", self._stats)
        self.DeclareStateOutputPort("body_state", self._x)
        self.DeclareVectorOutputPort("estimate_time", 1, self._calc_time,
                                     prerequisites_of_calc={self.discrete_state_ticket(self._aux)})

    def _calc_time(self, context, output):
        output.SetFromVector(context.get_discrete_state(self._aux).get_value()[:1])

    def _update(self, context, state):
        f = self.filter
        f.x = context.get_discrete_state(self._x).get_value().copy()
        f.P = context.get_discrete_state(self._P).get_value().reshape(NE, NE).copy()
        aux = context.get_discrete_state(self._aux).get_value().copy()
        (f.stats.imu_samples, f.stats.imu_rejected, f.stats.mocap_updates,
         f.stats.mocap_rejected) = (int(v) for v in context.get_discrete_state(
             self._stats).get_value())
        t_filter, t_imu, t_mocap = aux[0], aux[1], aux[2]
        held = aux[3:9]
        # events in time order: new IMU samples (they change the held reading) and a new
        # mocap sample (fused at its own time when the filter has not passed it yet)
        events = []
        for r in np.asarray(self.get_input_port(0).Eval(context)).reshape(self.imu_buffer, 7):
            if r[0] >= 0.0 and r[0] > t_imu:
                events.append((r[0], 0, r[1:7]))
        m = np.asarray(self.get_input_port(1).Eval(context))
        if m[0] >= 0.0 and m[0] > t_mocap:
            events.append((m[0], 1, m[1:8]))
        segments = []   # propagation pieces, pushed through the filter in one go

        for t_event, kind, data in sorted(events, key=lambda e: (e[0], e[1])):
            if t_event > t_filter:
                segments.append((t_event - t_filter, held[0:3].copy(), held[3:6].copy()))
                t_filter = t_event
            if kind == 0:
                t_imu = t_event
                f.stats.imu_samples += 1
                if np.all(np.isfinite(data)):
                    held = data.copy()
                else:
                    f.stats.imu_rejected += 1       # keep the previous reading
            else:
                t_mocap = t_event
                f.predict(segments)
                segments = []
                f.update_mocap(data[0:3], data[3:7])
        t = context.get_time()
        if t > t_filter:
            segments.append((t - t_filter, held[0:3].copy(), held[3:6].copy()))
            t_filter = t
        f.predict(segments)
        state.get_mutable_vector(self._x).SetFromVector(f.x)
        state.get_mutable_vector(self._P).SetFromVector(f.P.ravel())
        state.get_mutable_vector(self._aux).SetFromVector(np.r_[t_filter, t_imu, t_mocap, held])
        st = f.stats
        state.get_mutable_vector(self._stats).SetFromVector(
            [st.imu_samples, st.imu_rejected, st.mocap_updates, st.mocap_rejected])

    def _calc_estimate(self, context, output):
        x = context.get_discrete_state(self._x).get_value()
        aux = context.get_discrete_state(self._aux).get_value()
        q = x[6:10]
        R = rotation_matrix(q)
        w_B = aux[3:6] - x[10:13]
        o_W = R @ self.o_BE
        out = np.empty(13)
        out[0:3] = x[0:3] + o_W
        out[3:6] = x[3:6] + np.cross(R @ w_B, o_W)
        out[6:10] = q
        out[10:13] = w_B
        output.SetFromVector(out)


class FtSensorModel(LeafSystem):
    """Samples the ``ft_sensor`` joint reaction with noise and turns it into f_c in W.

    .. pydrake_system::

        name: FtSensorModel
        input_ports:
        - wrench
        - estimated_state
        output_ports:
        - force
        - status

    ``wrench`` is :class:`apc_drake.hexarotor.plant.FtSensorWrench`'s [torque; force] of
    the body on the tool tip at E, in E (= body axes).  Each sample adds noise, removes
    the tool tip's weight and rotates with the *estimated* attitude:
    ``f_c = -R_WB F_E + m_tip g z_W`` (the environment's force on the tip, quasi-static).
    A non-finite sample is rejected (the previous value is held; ``status`` counts
    [samples, rejected]).
    """

    STREAM = 3

    def __init__(self, ft: FtConfig, robot: RobotConfig, seed: int):
        super().__init__()
        self.cfg, self.seed = ft, int(seed)
        self.m_tip = robot.tool_tip_mass
        self.period = 1.0 / ft.rate
        self.DeclareVectorInputPort("wrench", 6)
        self.DeclareVectorInputPort("estimated_state", 13)
        self._f = self.DeclareDiscreteState(3)
        self._status = self.DeclareDiscreteState(2)
        self.DeclarePeriodicDiscreteUpdateEvent(self.period, 0.0, self._update)
        self.DeclareStateOutputPort("force", self._f)
        self.DeclareStateOutputPort("status", self._status)

    def _update(self, context, state):
        n, rejected = context.get_discrete_state(self._status).get_value()
        noise = standard_normal(self.seed, self.STREAM, int(n), 3)
        F = np.asarray(self.get_input_port(0).Eval(context))[3:6]
        F = F + self.cfg.force_noise * noise
        q = np.asarray(self.get_input_port(1).Eval(context))[6:10]
        norm = math.sqrt(float(q @ q)) if np.all(np.isfinite(q)) else 0.0
        if np.all(np.isfinite(F)) and norm > 0.5:
            R = rotation_matrix(q / norm)
            f = -R @ F + np.array([0.0, 0.0, self.m_tip * GRAVITY])
            state.get_mutable_vector(self._f).SetFromVector(f)
        else:
            rejected += 1
        state.get_mutable_vector(self._status).SetFromVector([n + 1, rejected])


def butterworth_state_space(ft: FtConfig):
    """Discrete state-space (A, B, C, D) of the Butterworth low-pass for one channel."""
    b, a = scipy.signal.butter(ft.order, ft.cutoff, btype="low", fs=ft.rate)
    # tf2ss is pure polynomial algebra: b(z)/a(z) = C (zI - A)^-1 B + D
    return scipy.signal.tf2ss(b, a)


def make_butterworth(ft: FtConfig, channels: int = 3) -> LinearSystem:
    """The Butterworth low-pass of every channel as one discrete Drake ``LinearSystem``
    at the sensor rate (coefficients from ``scipy.signal.butter``)."""
    A, B, C, D = butterworth_state_space(ft)
    I = np.eye(channels)
    return LinearSystem(np.kron(I, A), np.kron(I, B), np.kron(I, C), np.kron(I, D),
                        time_period=1.0 / ft.rate)


class Deadband(LeafSystem):
    """Per-axis deadband of half-width ``width`` (N).

    .. pydrake_system::

        name: Deadband
        input_ports:
        - u
        output_ports:
        - y

    ``mode="hard"`` (default): ``y = u`` where ``|u| > width``, else 0 (unbiased above
    the threshold, a jump of ``width`` at it).  ``mode="shifted"``:
    ``y = sign(u) max(|u| - width, 0)`` (continuous, biased by ``width``).  See
    :class:`apc_drake.config.FtConfig`.
    """

    MODES = ("hard", "shifted")

    def __init__(self, width: float, size: int = 3, mode: str = "hard"):
        super().__init__()
        if mode not in self.MODES:
            raise ValueError(f"deadband mode must be one of {self.MODES}, got {mode!r}")
        self.width = float(width)
        self.mode = mode
        self.DeclareVectorInputPort("u", size)
        self.DeclareVectorOutputPort("y", size, self._calc)

    def _calc(self, context, output):
        u = np.asarray(self.get_input_port(0).Eval(context))
        if self.mode == "hard":
            output.SetFromVector(np.where(np.abs(u) > self.width, u, 0.0))
        else:
            output.SetFromVector(np.sign(u) * np.maximum(np.abs(u) - self.width, 0.0))

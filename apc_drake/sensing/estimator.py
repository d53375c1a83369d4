"""The UKF of :mod:`apc_drake.sensing.ukf` as a Drake block that owns its events.

.. pydrake_system::

    name: UkfEstimator
    input_ports:
    - imu_measurement
    - mocap_sample
    output_ports:
    - estimated_state
    - covariance
    - estimator_status
    - body_state
    - estimate_time

One periodic update at the IMU rate: the IMU sample held since the previous tick
(``imu_measurement``, [gyro, accel] in B) propagates the filter over the tick
(*predict at the IMU rate*); when a new motion-capture sample has arrived
(``mocap_sample``, see :mod:`apc_drake.sensing.mocap`) it is fused at its own time stamp
if the filter has not passed it yet, else at once (latency; the delayed measurement is
then treated as current) (*correct at the mocap rate*).  Non-finite IMU samples are
skipped (the previous sample is held); non-finite or outlying mocap samples are
rejected; both are counted in ``estimator_status``.

Outputs: ``estimated_state`` (13) ``[p_WE, v_WE, q_WB, w_B]`` *at the current time*: the
filter's mean propagated from its last update with the held IMU sample (the prediction
the next update will make), through the tool offset; ``w_B`` is the held gyro sample
minus the estimated bias.  ``covariance`` (15x15 row-major, error state
``[dp, dv, dtheta, db_g, db_a]``), ``estimator_status``
(:data:`ESTIMATOR_STATUS_FIELDS`, running counts), ``body_state`` (16, the nominal state
``[p_WB, v_WB, q_WB, b_g, b_a]`` of the last update) and ``estimate_time`` (1, the time of
the last update).
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import LeafSystem

from apc_drake.config import GRAVITY, ImuConfig, MocapConfig, UkfConfig
from apc_drake.hexarotor.tool import ESTIMATED_STATE_SIZE, tool_state
from apc_drake.sensing import ukf_kernels
from apc_drake.sensing.ukf import NE, NX, Ukf

ESTIMATOR_STATUS_FIELDS = ("imu_samples", "imu_rejected", "mocap_updates", "mocap_rejected")


class UkfEstimator(LeafSystem):
    """See the module docstring.  ``x0`` (16) is the initial nominal state; ``o_BE``
    the tool offset used for ``estimated_state``."""

    def __init__(self, ukf: UkfConfig, imu: ImuConfig, mocap: MocapConfig, x0, o_BE):
        super().__init__()
        self.filter = Ukf(ukf, imu, mocap, x0)
        self.o_BE = np.asarray(o_BE, float)
        self.period = 1.0 / imu.rate
        self.DeclareVectorInputPort("imu_measurement", 6)
        self.DeclareVectorInputPort("mocap_sample", 9)
        self._x = self.DeclareDiscreteState(self.filter.x)
        self._P = self.DeclareDiscreteState(self.filter.P.ravel())
        # [time of the filter state, t_taken of the last fused mocap sample,
        #  the held IMU sample: gyro (3), specific force (3)]; until the first sample the
        #  held reading is that of hover at rest
        self._aux = self.DeclareDiscreteState(np.r_[0.0, -np.inf, np.zeros(3), 0.0, 0.0,
                                                    GRAVITY])
        self._stats = self.DeclareDiscreteState(len(ESTIMATOR_STATUS_FIELDS))
        self.DeclarePeriodicDiscreteUpdateEvent(self.period, 0.0, self._update)
        deps = {self.discrete_state_ticket(self._x), self.discrete_state_ticket(self._aux),
                self.time_ticket()}
        self.DeclareVectorOutputPort("estimated_state", ESTIMATED_STATE_SIZE,
                                     self._calc_estimate, prerequisites_of_calc=deps)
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
        t = context.get_time()
        t_filter, t_mocap = aux[0], aux[1]
        held = aux[2:8]
        sample = np.asarray(self.get_input_port(0).Eval(context), float)
        if t > t_filter:           # the sample held since the previous tick
            f.stats.imu_samples += 1
            if np.all(np.isfinite(sample)):
                held = sample
            else:
                f.stats.imu_rejected += 1
        m = np.asarray(self.get_input_port(1).Eval(context), float)
        new_mocap = m[0] > 0.5 and m[1] > t_mocap
        if new_mocap and t_filter <= m[1] <= t:
            if m[1] > t_filter:
                f.predict([(m[1] - t_filter, held[0:3], held[3:6])])
                t_filter = m[1]
            f.update_mocap(m[2:5], m[5:9])
            t_mocap = m[1]
        elif new_mocap:
            if t > t_filter:
                f.predict([(t - t_filter, held[0:3], held[3:6])])
                t_filter = t
            f.update_mocap(m[2:5], m[5:9])
            t_mocap = m[1]
        if t > t_filter:
            f.predict([(t - t_filter, held[0:3], held[3:6])])
            t_filter = t
        state.get_mutable_vector(self._x).SetFromVector(f.x)
        state.get_mutable_vector(self._P).SetFromVector(f.P.ravel())
        state.get_mutable_vector(self._aux).SetFromVector(np.r_[t_filter, t_mocap, held])
        st = f.stats
        state.get_mutable_vector(self._stats).SetFromVector(
            [st.imu_samples, st.imu_rejected, st.mocap_updates, st.mocap_rejected])

    def _calc_estimate(self, context, output):
        x = context.get_discrete_state(self._x).get_value()
        aux = context.get_discrete_state(self._aux).get_value()
        dt = context.get_time() - aux[0]
        gyro, accel = aux[2:5], aux[5:8]
        if dt > 0.0:
            propagated = np.empty(NX)
            ukf_kernels.imu_step(np.asarray(x, float), np.asarray(gyro, float),
                                 np.asarray(accel, float), float(dt), propagated)
            x = propagated
        output.SetFromVector(tool_state(x[0:3], x[3:6], x[6:10], gyro - x[10:13], self.o_BE))


def initial_nominal_state(initial_position, initial_yaw_deg: float) -> np.ndarray:
    """The UKF's initial nominal state: the known initial pose at rest, zero biases."""
    yaw = np.deg2rad(initial_yaw_deg)
    x0 = np.zeros(NX)
    x0[0:3] = initial_position
    x0[6:10] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    return x0

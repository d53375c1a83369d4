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

Health (``sensors.ukf``): while the IMU sample is stale the process noise is inflated
(``imu_outage_*_density``) so that the covariance covers the held sample's error and
the gate keeps accepting the motion-capture samples that correct it; after
``max_consecutive_rejections`` gate rejections in a row the pose is re-initialized from
the next sample (covariance back to its initial value, velocity uncertainty raised);
``estimator_status`` reports both and a ``degraded`` flag.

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
from apc_drake.hexarotor.tool import ESTIMATED_STATE_SIZE
from apc_drake.sensing import ukf_kernels
from apc_drake.sensing.ukf import NE, NX, Ukf

ESTIMATOR_STATUS_FIELDS = ("imu_samples", "imu_rejected", "mocap_updates", "mocap_rejected",
                           "consecutive_rejections", "resets", "degraded")
"""``estimator_status``: running counts of IMU samples (and of those skipped as
non-finite), of fused and rejected motion-capture samples, the current run of gate
rejections, the number of pose re-initializations, and ``degraded`` (1 while the IMU
sample is stale or no motion-capture sample was fused for ``ukf.degraded_after`` s)."""


class UkfEstimator(LeafSystem):
    """See the module docstring.  ``x0`` (16) is the initial nominal state; ``o_BE``
    the tool offset used for ``estimated_state``."""

    def __init__(self, ukf: UkfConfig, imu: ImuConfig, mocap: MocapConfig, x0, o_BE):
        super().__init__()
        self.filter = Ukf(ukf, imu, mocap, x0)
        f = self.filter
        self._constants = (f.wm, f.wc, float(f._scale), f._q_rates, f.q_outage, f.R_mocap,
                           float(f.GATE), int(ukf.max_consecutive_rejections), f.P_reset,
                           float(ukf.degraded_after))
        self.o_BE = np.ascontiguousarray(o_BE, dtype=float)
        self.period = 1.0 / imu.rate
        self._imu_port = self.DeclareVectorInputPort("imu_measurement", 6)
        self._mocap_port = self.DeclareVectorInputPort("mocap_sample", 9)
        # one state vector (ukf_kernels.STATE_SIZE): x, P, [t_filter, t_mocap, held IMU
        # sample (gyro, specific force)], counts; until the first sample the held reading
        # is that of hover at rest
        s0 = np.zeros(ukf_kernels.STATE_SIZE)
        s0[0:16] = f.x
        s0[16:241] = f.P.ravel()
        s0[242] = -np.inf
        s0[248] = GRAVITY
        self._s = self.DeclareDiscreteState(s0)
        self.DeclarePeriodicDiscreteUpdateEvent(self.period, 0.0, self._update)
        deps = {self.discrete_state_ticket(self._s), self.time_ticket()}
        self.DeclareVectorOutputPort("estimated_state", ESTIMATED_STATE_SIZE,
                                     self._calc_estimate, prerequisites_of_calc=deps)
        state_dep = {self.discrete_state_ticket(self._s)}
        self.DeclareVectorOutputPort("covariance", NE * NE, self._calc_covariance,
                                     prerequisites_of_calc=state_dep)
        self.DeclareVectorOutputPort("estimator_status", len(ESTIMATOR_STATUS_FIELDS),
                                     self._calc_status, prerequisites_of_calc=state_dep)
        self.DeclareVectorOutputPort("body_state", NX, self._calc_body,
                                     prerequisites_of_calc=state_dep)
        self.DeclareVectorOutputPort("estimate_time", 1, self._calc_time,
                                     prerequisites_of_calc=state_dep)

    def _state(self, context) -> np.ndarray:
        return context.get_discrete_state(self._s).get_value()

    def _calc_time(self, context, output):
        output.SetFromVector(self._state(context)[241:242])

    def _calc_covariance(self, context, output):
        output.SetFromVector(self._state(context)[16:241])

    def _calc_status(self, context, output):
        output.SetFromVector(self._state(context)[ukf_kernels.STATUS])

    def _calc_body(self, context, output):
        output.SetFromVector(self._state(context)[0:16])

    def _update(self, context, state):
        # (copies: the kernel is compiled for writable float arrays)
        s = np.array(self._state(context), float)
        sample = np.array(self._imu_port.Eval(context), float)
        mocap = np.array(self._mocap_port.Eval(context), float)
        state.get_mutable_vector(self._s).SetFromVector(ukf_kernels.ukf_tick(
            s, float(context.get_time()), sample, mocap, *self._constants))

    def _calc_estimate(self, context, output):
        out = np.empty(ESTIMATED_STATE_SIZE)
        ukf_kernels.estimate_at(self._state(context), float(context.get_time()), self.o_BE, out)
        output.SetFromVector(out)


def initial_nominal_state(initial_position, initial_yaw_deg: float) -> np.ndarray:
    """The UKF's initial nominal state: the known initial pose at rest, zero biases."""
    yaw = np.deg2rad(initial_yaw_deg)
    x0 = np.zeros(NX)
    x0[0:3] = initial_position
    x0[6:10] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    return x0

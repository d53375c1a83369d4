"""Sources of the closed loop: the motion reference and the external force."""

from __future__ import annotations

import numpy as np
from pydrake.math import RollPitchYaw
from pydrake.systems.framework import LeafSystem
from pydrake.trajectories import PiecewisePolynomial
from pydrake.systems.primitives import TrajectorySource

from apc_drake.config import ExternalForceConfig, ReferenceConfig
from apc_drake.nmpc.ocp import REF


class WaypointTrajectory:
    """Rest-to-rest quintic blends between ``[t, x, y, z]`` waypoints (holds outside).

    :meth:`evaluate` returns position, velocity and acceleration at an array of times.
    """

    def __init__(self, waypoints, hold_position):
        wp = np.asarray(waypoints, float).reshape(-1, 4)
        if wp.shape[0] == 0:
            wp = np.array([[0.0, *hold_position]])
        self.t = wp[:, 0]
        self.p = wp[:, 1:]

    def evaluate(self, times):
        """(position, velocity, acceleration) at ``times`` (arrays of shape (n, 3))."""
        times = np.atleast_1d(np.asarray(times, float))
        idx = np.searchsorted(self.t, times, side="right")  # waypoint index after t
        n_wp = len(self.t)
        p = np.empty((times.size, 3))
        v = np.zeros((times.size, 3))
        a = np.zeros((times.size, 3))
        before = idx == 0
        after = idx >= n_wp
        p[before] = self.p[0]
        p[after] = self.p[-1]
        inside = ~(before | after)
        if np.any(inside):
            i = idx[inside]
            t0, t1 = self.t[i - 1], self.t[i]
            T = t1 - t0
            tau = (times[inside] - t0) / T
            s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
            ds = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / T
            dds = (60 * tau - 180 * tau**2 + 120 * tau**3) / T**2
            d = self.p[i] - self.p[i - 1]
            p[inside] = self.p[i - 1] + s[:, None] * d
            v[inside] = ds[:, None] * d
            a[inside] = dds[:, None] * d
        return p, v, a


class ReferenceSource(LeafSystem):
    """The NMPC reference over the horizon.

    .. pydrake_system::

        name: ReferenceSource
        output_ports:
        - reference

    ``reference`` ((N+1) x 19): the tool-tip reference at t + k h, k = 0..N, with level
    attitude at ``yaw_deg`` and zero angular velocity / acceleration.
    """

    def __init__(self, config: ReferenceConfig, hold_position, num_intervals: int,
                 interval: float):
        super().__init__()
        self.trajectory = WaypointTrajectory(config.waypoints, hold_position)
        self._offsets = interval * np.arange(num_intervals + 1)
        q = RollPitchYaw(0.0, 0.0, np.deg2rad(config.yaw_deg)).ToQuaternion()
        self._q = np.array([q.w(), q.x(), q.y(), q.z()])
        self._final = None        # the constant reference after the last waypoint
        self.DeclareVectorOutputPort("reference", (num_intervals + 1) * REF.size, self._calc)

    def reference_at(self, t: float) -> np.ndarray:
        """The (N+1, 19) reference array at time t."""
        if t >= self.trajectory.t[-1]:     # past the last waypoint: the held final pose
            if self._final is None:
                self._final = self._evaluate(t)
            return self._final.copy()
        return self._evaluate(t)

    def _evaluate(self, t: float) -> np.ndarray:
        p, v, a = self.trajectory.evaluate(t + self._offsets)
        ref = np.zeros((self._offsets.size, REF.size))
        ref[:, REF.p], ref[:, REF.v], ref[:, REF.a] = p, v, a
        ref[:, REF.q] = self._q
        return ref

    def _calc(self, context, output):
        output.SetFromVector(self.reference_at(context.get_time()).ravel())


def make_force_source(config: ExternalForceConfig) -> TrajectorySource:
    """The external force pulse as Drake's TrajectorySource on a zero-order-hold
    PiecewisePolynomial: ``force`` (N, on the tool tip, in W) during [start, end),
    zero elsewhere (and always zero when not enabled)."""
    return _pulse(config, config.force)


def make_torque_source(config: ExternalForceConfig) -> TrajectorySource:
    """The external torque pulse, as :func:`make_force_source`: ``torque`` (N m, on the
    tool tip about E, in E) during [start, end), zero elsewhere."""
    return _pulse(config, config.torque)


def _pulse(config: ExternalForceConfig, value) -> TrajectorySource:
    f = np.asarray(value, float)
    zero = np.zeros(3)
    # (the hold after the pulse needs a last breakpoint after ``end``: 1 s, or more where
    # ``end`` is so large that end + 1 == end)
    after = config.end + max(1.0, 1e-6 * abs(config.end))
    if not config.enabled or config.end <= config.start:
        times, values = [0.0, 1.0], [zero, zero]
    elif config.start <= 0.0:
        times, values = [0.0, config.end, after], [f, zero, zero]
    else:
        times = [0.0, config.start, config.end, after]
        values = [zero, f, zero, zero]
    pp = PiecewisePolynomial.ZeroOrderHold(times, np.column_stack(values))
    return TrajectorySource(pp, output_derivative_order=0, zero_derivatives_beyond_limits=True)

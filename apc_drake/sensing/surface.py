"""Online estimate of the contact surface: a Kelvin-Voigt plane fitted by recursive least
squares from the contact force and the tool-tip state.

.. pydrake_system::

    name: SurfaceEstimator
    input_ports:
    - estimated_state
    - contact_force
    output_ports:
    - surface

The model: a plane with unit normal ``n`` pointing into the surface and offset ``s``
(the surface is ``n.p = s``), penetration ``delta = n.p_WE - s``, and while
``delta > 0`` a normal force ``phi = k delta + d n.v_WE`` pushing the tool out,
``f = -n max(phi, 0)``.  With an anchor point ``a``,

    phi = k n.(p - a) + d (n.v) + c,      c = -k (s - n.a)

is linear in ``theta = [k, d, c]``, with ``a`` the prior point until the first contact and
the tool's position at that instant afterwards (so that the normal's noise is not
multiplied by the distance to a far point): each accepted sample updates ``theta`` and its
covariance ``P`` by recursive least squares with forgetting (``forgetting_factor``),
``P`` capped at its prior so that it cannot wind up.  The normal is the direction of the
measured force low-passed with ``normal_time_constant`` (the force vector is averaged,
so that weak, noisy samples weigh little; with friction it tilts towards the friction
force, by at most the friction angle).

An update is made only

* in contact: ``|f| > contact_force``; outside contact the estimate is held, and
* for the stiffness and damping, with excitation: the penetration ``n.p`` has moved by
  ``min_displacement`` (and three standard deviations of the tool position's noise)
  since the last accepted update, or the normal speed exceeds ``min_speed`` (and three
  of the velocity's).  A tool resting still on the surface gives the same regressor
  again and again, which identifies only the static force ``k delta + c``, not ``k``
  and ``s`` apart: such samples are refused for ``k`` and ``d`` (counted in
  ``refused``) and update the offset ``c`` alone, along ``[0, 0, 1]``.

The force a controller reads has passed a low-pass filter (the FT chain's Butterworth).
Since the model is linear in ``theta``, filtering both sides with the same filter keeps
it exact: with ``state_filter`` the tool state passes the same filter before it enters
the regressor, and a sample is used only once contact has lasted ``settle_time`` (the
filter's memory), because across a contact loss the filtered force mixes contact and
free flight, which no plane explains (an impact's filtered force outlasts the contact).

The fit is bilinear in the stiffness and the offset: ``k (n.p - s)`` is the same for a
stiff surface near the tool and a soft one far from it, and a fit whose position
regressor carries little of the force (the estimated tool position's noise and lag are
comparable to the sub-millimetre penetrations) slides along that curve, to the 1 N/m
stiffness floor and a surface metres to kilometres on the tool's side (the wall Monte
Carlo's crashed runs; docs/force_models.md).  The tool's motion bounds the surface: it
is not on the tool's side of where the tool was last free of contact (by more than three
standard deviations of the tool position, that sample's step and the prior stiffness's
penetration at the contact threshold), nor, in contact, beyond the tool.  An estimate
outside is moved back to the bound (:func:`bound_offset`; counted in ``bounded``), in
contact along the curve of equal static force at the tool.

The guard (:func:`credible`, at every update): an estimate with its stiffness at the
floor, an offset less certain than the prior's, or the surface beyond that bound is not
credible (``credible`` 0, counted in ``not_credible``); the ``environment`` prediction
then holds the measured force instead (:func:`apc_drake.nmpc.ocp.environment_parameters`).

Non-finite inputs are skipped (counted as refused).  ``surface`` (:data:`SURFACE_FIELDS`) is
``[n (3), point (3), k, d, std_offset, std_k, std_d, in_contact, updates, refused,
credible, not_credible, bounded]``;
:func:`predicted_force` evaluates the model at a tool state (no force outside contact,
and a force as soon as the predicted tool reaches the estimated surface).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.signal
from pydrake.systems.framework import BasicVector, LeafSystem

from apc_drake.config import Scenario, SurfaceEstimatorConfig
from apc_drake.hexarotor.tool import ESTIMATED_STATE_SIZE

SURFACE_FIELDS = ("n_x", "n_y", "n_z", "point_x", "point_y", "point_z", "k", "d",
                  "std_offset", "std_k", "std_d", "in_contact", "updates", "refused",
                  "credible", "not_credible", "bounded")
"""The columns of the ``surface`` output port: the normal ``n``, a point of the estimated
surface near the contact (``a + (s - n.a) n``), stiffness, damping, the standard
deviations of the offset along ``n``, of ``k`` and of ``d``, and the counters; then
whether the estimate is credible (:func:`credible`; 1 or 0: the ``environment``
prediction uses it only when 1), the number of updates at which it was not, and the
number of updates at which the surface was moved back to the bound the tool's motion
sets (:func:`bound_offset`)."""

# discrete state layout
_THETA = slice(0, 3)
_P = slice(3, 12)
_N = slice(12, 15)    # the low-passed force on the tool, -n |f|
_LAST = 15            # n.p at the last accepted update
_UPDATES, _REFUSED, _CONTACT, _HAVE_LAST = 16, 17, 18, 19
_ANCHOR = slice(20, 23)  # the point a of the regressor n.(p - a)
_FREE = slice(23, 26)    # the tool's position at the last sample out of contact
_FREE_STEP = 26          # how far the tool moved along n over that sample's step, |n.v| dt
_CREDIBLE, _NOT_CREDIBLE, _BOUNDED = 27, 28, 29
_SIZE = 30

STIFFNESS_FLOOR = 1.0
"""The fit's smallest stiffness (N/m): an estimate there has been clamped, not fitted."""


def prior_point(config: SurfaceEstimatorConfig, scenario: Scenario | None = None) -> np.ndarray:
    """The prior surface point: ``config.point``, else the scenario's wall face
    (``[wall.face_x, 0, 0]``), else the origin."""
    if config.point:
        return np.asarray(config.point, float)
    if scenario is not None:
        return np.array([scenario.wall.face_x, 0.0, 0.0])
    return np.zeros(3)


class SurfaceEstimator(LeafSystem):
    """The surface estimate as a periodic Drake block (see the module docstring).

    Inputs ``estimated_state`` (13, ``[p_WE, v_WE, q_WB, w_B]``: the controllers' state
    input) and ``contact_force`` (3, the force on the tool in W, as the controller reads
    it); output ``surface``.  Usable without any controller: connect the two inputs."""

    def __init__(self, config: SurfaceEstimatorConfig, point=None, state_filter=None,
                 settle_time: float = 0.0, state_noise=(0.0, 0.0)):
        super().__init__()
        self.state_noise = tuple(float(x) for x in state_noise)
        self.config = config
        n0 = np.asarray(config.normal, float)
        self.n0 = n0 / np.linalg.norm(n0)
        self.point = np.zeros(3) if point is None else np.asarray(point, float)
        self.P0 = np.diag([config.stiffness_std ** 2, config.damping_std ** 2,
                           (config.stiffness * config.position_std) ** 2])
        self.period = 1.0 / config.rate
        # (A, B, C, D) of one channel of the filter the force passed, at this rate
        self.filter = None if state_filter is None else [np.atleast_2d(np.asarray(m, float))
                                                         for m in state_filter]
        self.settle_steps = int(math.ceil(settle_time / self.period - 1e-9))
        self._nf = 0 if self.filter is None else self.filter[0].shape[0]
        self._state = self.DeclareDiscreteState(self._initial())
        self._x = self.DeclareVectorInputPort("estimated_state", ESTIMATED_STATE_SIZE)
        self._f = self.DeclareVectorInputPort("contact_force", 3)
        self.DeclarePeriodicDiscreteUpdateEvent(self.period, 0.0, self._update)
        self.DeclareVectorOutputPort("surface", len(SURFACE_FIELDS), self._output,
                                     prerequisites_of_calc={self.xd_ticket()})

    def _initial(self) -> np.ndarray:
        z = np.zeros(_SIZE)
        z[_THETA] = [self.config.stiffness, self.config.damping, 0.0]
        z[_P] = self.P0.ravel()
        z[_N] = -self.n0 * max(self.config.contact_force, 1e-3)
        z[_ANCHOR] = self.point
        # before the tool is seen out of contact: the prior surface, 3 standard deviations
        # short of it, bounds the surface on the tool's side
        z[_FREE] = self.point - 3.0 * self.config.position_std * self.n0
        z[_CREDIBLE] = 1.0
        # the filter's state for the 6 channels of [p, v] (started at rest at the first
        # sample), and the number of updates in contact in a row
        return np.concatenate([z, np.zeros(6 * self._nf + 2)])

    # -- the update
    def _update(self, context, discrete_state):
        z = context.get_discrete_state(self._state).get_value().copy()
        x = self._x.Eval(context)
        f = self._f.Eval(context)
        p, v = x[0:3], x[3:6]
        if self.filter is not None and np.all(np.isfinite(x[0:6])):
            A, B, C, D = self.filter
            nf = self._nf
            xf = z[_SIZE:_SIZE + 6 * nf].reshape(6, nf)
            if not z[-2]:                         # first sample: start at steady state
                xf[:] = np.linalg.solve(np.eye(nf) - A, B[:, 0])[None, :] * x[0:6, None]
                z[-2] = 1.0
            y = (xf @ C[0]) + D[0, 0] * x[0:6]
            xf[:] = xf @ A.T + x[0:6, None] * B[:, 0][None, :]
            z[_SIZE:_SIZE + 6 * nf] = xf.ravel()
            p, v = y[0:3], y[3:6]
        in_contact = bool(np.all(np.isfinite(f)) and np.linalg.norm(f) > self.config.contact_force)
        z[-1] = z[-1] + 1 if in_contact else 0
        if in_contact and z[-1] <= self.settle_steps:      # the filter has not settled
            z[_CONTACT] = 1.0
            z[_REFUSED] += 1
        else:
            z[:_SIZE] = update(z[:_SIZE], p, v, f, self.config, self.point, self.period,
                               self.P0, self.state_noise)
        z[:_SIZE] = judge(z[:_SIZE], self.config, self.state_noise)
        discrete_state.get_mutable_vector(self._state).SetFromVector(z)

    def _output(self, context, output: BasicVector):
        z = context.get_discrete_state(self._state).get_value()
        output.SetFromVector(surface_from_state(z, self.point))


def update(z: np.ndarray, p: np.ndarray, v: np.ndarray, f: np.ndarray,
           config: SurfaceEstimatorConfig, point: np.ndarray, dt: float,
           P0: np.ndarray, state_noise=(0.0, 0.0)) -> np.ndarray:
    """One estimator step on the state vector ``z`` (returns the new one);
    ``state_noise``: standard deviations of the tool state along the normal (position,
    velocity), folded into the residual variance."""
    z = z.copy()
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v)) and np.all(np.isfinite(f))):
        z[_REFUSED] += 1
        return z
    magnitude = float(np.linalg.norm(f))
    z[_CONTACT] = 1.0 if magnitude > config.contact_force else 0.0
    if not z[_CONTACT]:
        # free of contact here: the surface is not on the tool's side of this point
        n = _normal(z)
        z[_FREE] = p
        z[_FREE_STEP] = abs(float(n @ v)) * dt
        return bound_offset(z, p, config, state_noise[0], keep_force=False)
    # the normal: the direction of the low-passed force on the tool, reversed (the force
    # vector is averaged, not its direction, so that weak, noisy samples weigh little)
    a = dt / (config.normal_time_constant + dt)
    z[_N] = (1.0 - a) * z[_N] + a * f
    n = _normal(z)
    if not z[_HAVE_LAST]:
        # first contact: anchor the regressor at the tool, where the surface is, so that
        # the normal's noise is not multiplied by the distance to the prior point
        k = z[_THETA][0]
        s_now = float(n @ z[_ANCHOR]) - z[_THETA][2] / k
        z[_ANCHOR] = p
        z[_THETA][2] = -k * (s_now - float(n @ p))
    np_ = float(n @ p)
    sigma_p, sigma_v = state_noise
    # excitation of k and d: a penetration change or a normal speed well above what the
    # tool state's own noise would show; otherwise only the offset is fitted (k and d
    # move only through their correlation with it)
    excited = (not z[_HAVE_LAST]
               or abs(np_ - z[_LAST]) >= max(config.min_displacement, 3.0 * sigma_p)
               or abs(float(n @ v)) >= max(config.min_speed, 3.0 * sigma_v))
    h = np.array([float(n @ (p - z[_ANCHOR])), float(n @ v), 1.0])
    y = -float(n @ f)
    theta = z[_THETA]
    P = z[_P].reshape(3, 3)
    r = config.force_noise ** 2 + (theta[0] * sigma_p) ** 2 + (theta[1] * sigma_v) ** 2
    direction = h if excited else np.array([0.0, 0.0, 1.0])
    Ph = P @ direction
    gain = Ph / (r + float(direction @ Ph))
    theta = theta + gain * (y - float(h @ theta))
    P = (P - np.outer(gain, Ph)) / config.forgetting_factor
    P = 0.5 * (P + P.T)
    # cap the covariance at the prior (no wind-up while excitation is poor)
    scale = max(1.0, float(np.max(np.diag(P) / np.diag(P0))))
    P /= scale
    theta[0] = max(theta[0], STIFFNESS_FLOOR)  # a stiffness stays positive
    theta[1] = max(theta[1], 0.0)
    z[_THETA] = theta
    z[_P] = P.ravel()
    if excited:
        z[_LAST] = np_
        z[_HAVE_LAST] = 1.0
        z[_UPDATES] += 1
    else:
        z[_REFUSED] += 1
    return bound_offset(z, p, config, sigma_p, keep_force=True)


def offset_bound(z: np.ndarray, config: SurfaceEstimatorConfig, sigma_p: float) -> float:
    """The smallest offset ``s`` (along the current normal) the tool's motion allows:
    the tool was free of contact at its last sample out of contact ``p_free``, so the
    surface is not on the tool's side of it by more than ``3 sigma_p`` (the tool
    position's noise) plus that sample's step ``|n.v| dt`` plus ``contact_force /
    stiffness`` (the penetration at which the prior surface reaches the contact
    threshold): ``s >= n.p_free - margin``."""
    n = _normal(z)
    margin = 3.0 * sigma_p + z[_FREE_STEP] + config.contact_force / config.stiffness
    return float(n @ z[_FREE]) - margin


def bound_offset(z: np.ndarray, p: np.ndarray, config: SurfaceEstimatorConfig,
                 sigma_p: float, keep_force: bool) -> np.ndarray:
    """Move an estimated surface that lies beyond :func:`offset_bound` (on the tool's
    side of where the tool was last free) back to the bound (counted in ``bounded``).

    ``phi = k n.(p - a) + d n.v + c`` is bilinear in the stiffness and the offset
    ``s = n.a - c / k``: a small motion of the tool in contact is explained as well by a
    stiff surface near the tool as by a soft one far from it (``k (n.p - s)`` the same),
    and a fit whose position regressor carries little of the force (noise, or a lag
    behind the force) slides along that curve to the stiffness floor and a surface
    metres away.  In contact (``keep_force``) the estimate is moved along that curve:
    the offset to the bound and the stiffness such that the static force at the tool,
    ``k (n.p - s)``, stays what it was, but the stiffness not raised beyond the prior's
    upper three standard deviations (``stiffness + 3 stiffness_std``; a tool barely past
    the bound would give any stiffness); out of contact only the offset moves.  In contact the surface is also not beyond the tool
    (``s <= n.p + 3 sigma_p``: the tool that measures a force has reached it); there
    only the offset moves."""
    n = _normal(z)
    k, d, c = z[_THETA]
    na = float(n @ z[_ANCHOR])
    s = na - c / k
    s_lo = offset_bound(z, config, sigma_p)
    s_hi = float(n @ p) + 3.0 * sigma_p if keep_force else np.inf
    if s_lo <= s <= s_hi or not s_lo < s_hi:
        return z
    z = z.copy()
    if s > s_hi:
        s_new = s_hi
    else:
        s_new = s_lo
        depth = float(n @ p) - s_lo
        static = k * (float(n @ p) - s)
        if keep_force and depth > 0.0 and static > 0.0:
            # no stiffer than the prior's upper 3 standard deviations, unless it already
            # was (repeated moves multiplied it up to 1e11 N/m in a wall Monte Carlo run)
            k_max = config.stiffness + 3.0 * config.stiffness_std
            k = max(min(static / depth, max(k, k_max)), STIFFNESS_FLOOR)
    z[_THETA] = [k, d, -k * (s_new - na)]
    if not keep_force and not z[_HAVE_LAST]:
        # before the first contact (the covariance still the prior's): the prior, moved
        # to where the tool's motion puts the surface (anchored there, so that its
        # offset keeps the prior's std instead of taking the stiffness's std times the
        # distance moved)
        z[_ANCHOR] = z[_ANCHOR] + (s_new - na) * n
        z[_THETA][2] = 0.0
    z[_BOUNDED] += 1
    return z


def credible(surface: np.ndarray, free_offset_bound: float,
             config: SurfaceEstimatorConfig) -> bool:
    """Whether an estimated surface (:data:`SURFACE_FIELDS`) may be used by the
    prediction: its stiffness above the floor (at the floor the fit was clamped, and the
    offset ``-c / k`` is the static force over 1 N/m: metres), its offset no less certain
    than the prior's (``std_offset <= position_std``: otherwise it says less about where
    the surface is than the prior did), and the surface not on the tool's side of where
    the tool was last free of contact (``n.point >= free_offset_bound``,
    :func:`offset_bound`: otherwise it predicts a contact force where the tool has
    measured none)."""
    s = np.asarray(surface, float)
    if not np.all(np.isfinite(s[:11])):
        return False
    n, point, k, std_offset = s[0:3], s[3:6], s[6], s[8]
    return bool(k > STIFFNESS_FLOOR and std_offset <= config.position_std
                and float(n @ point) >= free_offset_bound - 1e-9)


def judge(z: np.ndarray, config: SurfaceEstimatorConfig, state_noise=(0.0, 0.0)) -> np.ndarray:
    """Set ``credible`` (:func:`credible`) of the state ``z`` and count the updates at
    which the estimate was not."""
    z = z.copy()
    ok = credible(surface_from_state(z), offset_bound(z, config, state_noise[0]), config)
    z[_CREDIBLE] = 1.0 if ok else 0.0
    if not ok:
        z[_NOT_CREDIBLE] += 1
    return z


def _normal(z: np.ndarray) -> np.ndarray:
    return -z[_N] / np.linalg.norm(z[_N])


def surface_from_state(z: np.ndarray, point: np.ndarray | None = None) -> np.ndarray:
    """The ``surface`` output (:data:`SURFACE_FIELDS`) of the state ``z``."""
    n = _normal(z)
    k, d, c = z[_THETA]
    P = z[_P].reshape(3, 3)
    offset = -c / k                                     # s - n.a
    g = np.array([c / k ** 2, 0.0, -1.0 / k])           # d offset / d theta
    std = math.sqrt(max(float(g @ P @ g), 0.0))
    return np.concatenate([n, z[_ANCHOR] + offset * n,
                           [k, d, std, math.sqrt(max(P[0, 0], 0.0)),
                            math.sqrt(max(P[1, 1], 0.0)), z[_CONTACT], z[_UPDATES],
                            z[_REFUSED], z[_CREDIBLE], z[_NOT_CREDIBLE], z[_BOUNDED]]])


def predicted_force(surface: np.ndarray, p: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The force on the tool at tip position ``p`` and velocity ``v`` (W) that the
    estimated surface predicts: ``-n max(0, k delta + d n.v)`` while the penetration
    ``delta = n.(p - point)`` is positive, else zero."""
    n, point, k, d = surface[0:3], surface[3:6], surface[6], surface[7]
    delta = float(n @ (np.asarray(p, float) - point))
    if delta <= 0.0:
        return np.zeros(3)
    return -n * max(0.0, k * delta + d * float(n @ v))


def make_surface_estimator(scenario: Scenario) -> SurfaceEstimator:
    """The scenario's :class:`SurfaceEstimator`: its prior point from the wall face when
    ``surface_estimator.point`` is empty, and with ``estimation: ukf`` and
    ``align_with_force_path`` the tool state passed through the force path's
    Butterworth filter (at this block's rate), samples used once contact has lasted four
    times the force path's delay (:func:`apc_drake.sensing.ft.force_path_delay`)."""
    from apc_drake.config import uses_estimation
    from apc_drake.sensing.ft import force_path_delay

    config = scenario.surface_estimator
    sensors = uses_estimation(scenario)
    if not (sensors and config.align_with_force_path):
        return SurfaceEstimator(config, prior_point(config, scenario),
                                state_noise=config.state_noise if sensors else (0.0, 0.0))
    ft = scenario.sensors.ft
    b, a = scipy.signal.butter(ft.order, ft.cutoff, btype="low", fs=config.rate)
    return SurfaceEstimator(config, prior_point(config, scenario),
                            state_filter=scipy.signal.tf2ss(b, a),
                            settle_time=4.0 * force_path_delay(ft),
                            state_noise=config.state_noise)

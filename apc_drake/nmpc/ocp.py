"""The optimal control problem of eq. 6-8: discrete model, residuals, bounds.

Two variants share this code:

* ``impedance=True`` (PAC): the state is augmented with the impedance state
  ``chi = [delta, delta_dot]`` (eq. 5), integrated by the same RK4 step, and the
  residual compares the robot with the *modified* reference ``r + [delta, delta_dot,
  delta_ddot]`` predicted over the horizon.
* ``impedance=False`` (tracking, the baseline's inner loop): the robot state only; the
  reference it receives already contains the admittance filter's offsets.

Shooting: ``N`` intervals of ``h = horizon / N``, one fixed-step RK4 step each, input
held over the interval.  The quaternion is renormalized after every RK4 step (its
Jacobian includes the normalization), so node quaternions have unit norm.
The contact force the prediction carries over the horizon is ``nmpc.force_model``
(:mod:`apc_drake.nmpc.models.force`), for both variants.
Everything is vectorized over the nodes.  The two variants are two prediction models,
each written once as equations (:mod:`apc_drake.nmpc.models.pac`,
:mod:`apc_drake.nmpc.models.tracking`), whose RK4 sensitivities and residual Jacobians
are generated (:mod:`apc_drake.nmpc.codegen`).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from apc_drake.config import ImpedanceConfig, NmpcConfig, RobotConfig
from apc_drake.hexarotor.allocation import RobotModel
from apc_drake.hexarotor.model import (CHI, NU, X, ModelParams, impedance_matrices,
                                      mass_spring_damper)
from apc_drake.nmpc.models import hexarotor as hexarotor_model
from apc_drake.nmpc.models import pac as pac_model
from apc_drake.nmpc.models import rotational as rotational_model
from apc_drake.nmpc.models import tracking as tracking_model


class REF:
    """Index slices of one reference node r_k (19 numbers)."""

    p = slice(0, 3)
    v = slice(3, 6)
    a = slice(6, 9)
    q = slice(9, 13)
    w = slice(13, 16)
    w_dot = slice(16, 19)
    size = 19


RESIDUAL_SIZE = 18
"""Rows of the eq. 8 residual: position, velocity, acceleration, attitude, angular
velocity, angular acceleration errors (3 each)."""


def hover_reference(p_WE, num_nodes: int, q_WB=(1.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    """A constant reference (num_nodes, 19): hold ``p_WE`` at attitude ``q_WB``, at rest."""
    ref = np.zeros((num_nodes, REF.size))
    ref[:, REF.p] = p_WE
    ref[:, REF.q] = q_WB
    return ref


PREDICTION_MODELS = {"pac": pac_model, "tracking": tracking_model}
"""The prediction models by name (:mod:`apc_drake.nmpc.models`): each module has
``definition(force_model)`` and ``compiled(rows, force_model)``, and its parameter vector
is the robot's, the force model's, then its own (:func:`model_parameters`)."""


def prediction_model_name(use_impedance: bool) -> str:
    """Which entry of :data:`PREDICTION_MODELS` a controller uses: PAC's with the
    impedance in the prediction, else the tracking NMPC's."""
    return "pac" if use_impedance else "tracking"


NO_SURFACE = np.array([1.0, 0.0, 0.0, 1e3, 0.0, 0.0, 2.0e4, 80.0])
"""``environment`` before any surface is given (:meth:`OcpModel.set_surface`): a plane
1 km away, i.e. no contact predicted."""


HELD_FORCE_STIFFNESS = 1.0
"""The stiffness (N/m) of the plane :func:`held_force_surface` puts behind the tool: the
surface estimator's stiffness floor, 1 mN per mm of predicted motion, below what the FT
sensor resolves over any motion of a horizon (the ``constant`` model's held force)."""

_CREDIBLE = 14      # the "credible" entry of SURFACE_FIELDS (apc_drake.sensing.surface)


def held_force_surface(tool, force) -> np.ndarray:
    """A surface (the first 8 entries of :data:`apc_drake.sensing.surface.SURFACE_FIELDS`)
    whose force at the tool position ``tool`` is the measured ``force`` and stays it over
    the horizon: normal ``-force / |force|``, stiffness :data:`HELD_FORCE_STIFFNESS`, no
    damping, its point ``|force| / k`` behind the tool.  The ``environment`` prediction's
    fallback when the estimate is not credible: the ``constant`` model's held force
    (within ``nmpc.contact_smoothing``, the smooth force's departure).  No force, or a
    non-finite one, gives :data:`NO_SURFACE`."""
    f = np.asarray(force, float)
    p = np.asarray(tool, float)
    magnitude = float(np.linalg.norm(f)) if np.all(np.isfinite(f)) else 0.0
    if not (magnitude > 0.0 and np.all(np.isfinite(p))):
        return NO_SURFACE.copy()
    n = -f / magnitude
    k = HELD_FORCE_STIFFNESS
    return np.concatenate((n, p - n * magnitude / k, [k, 0.0]))


def environment_parameters(surface, mass: float, h: float, omega_h: float,
                           smoothing: float, tool=None, force=None) -> np.ndarray:
    """The ``environment`` force model's parameters [n, point, k, d, eps] from a
    ``surface`` (:data:`apc_drake.sensing.surface.SURFACE_FIELDS`, or its first 8
    entries): the stiffness capped at ``mass (omega_h / h)^2`` and the damping scaled
    with it, then capped at ``mass omega_h / h`` (``nmpc.contact_omega_h``: the contact's
    eigenvalues, ``h omega`` of its oscillation and ``h d / m`` of an overdamped one,
    within what one RK4 step per interval follows), the width ``eps = smoothing / (k
    ln 2)`` (``nmpc.contact_smoothing``).  A normal that is not finite or zero, or a
    stiffness that is not positive, gives :data:`NO_SURFACE`.

    A surface the estimator marks not credible (its ``credible`` entry 0, see
    :func:`apc_drake.sensing.surface.credible`) is not used: the parameters are those of
    :func:`held_force_surface` at the controller's tool position ``tool`` with the
    measured ``force`` (the held force, ``constant``'s prediction), or
    :data:`NO_SURFACE` without them."""
    s = np.asarray(surface, float)
    if s.size > _CREDIBLE and not s[_CREDIBLE] == 1.0:
        s = held_force_surface(np.full(3, np.nan) if tool is None else tool,
                               np.zeros(3) if force is None else force)
    s = s[:8]
    n, k, d = s[0:3], s[6], s[7]
    norm = float(np.linalg.norm(n)) if np.all(np.isfinite(s)) else 0.0
    if not (norm > 0.0 and k > 0.0):
        s = NO_SURFACE
        n, k, d, norm = s[0:3], s[6], s[7], 1.0
    k_pred = min(k, mass * (omega_h / h) ** 2)
    # (without the damping cap, an estimate at its stiffness floor with a large damping
    # made the predicted contact a fast decay RK4 amplified, h d / m up to 8.5: the
    # cost-to-go exploded and stage Hessians lost definiteness; docs/force_models.md)
    d_pred = min(max(d, 0.0) * k_pred / k, mass * omega_h / h)
    eps = smoothing / (k_pred * np.log(2.0))
    return np.concatenate((n / norm, s[3:6], [k_pred, d_pred, eps]))


FORCE_PARAMETERS = {
    "constant": lambda nmpc, P, surface, tool, force: np.zeros(0),
    "decaying": lambda nmpc, P, surface, tool, force: np.array(
        [1.0 / nmpc.force_time_constant]),
    "environment": lambda nmpc, P, surface, tool, force: environment_parameters(
        NO_SURFACE if surface is None else surface, P.mass, nmpc.interval,
        nmpc.contact_omega_h, nmpc.contact_smoothing, tool, force),
}
"""The parameters of each force model (:data:`apc_drake.nmpc.models.force.FORCE_MODELS`,
in its ``parameters`` order) from the config, the model's parameters and, for
``environment``, the surface (None: :data:`NO_SURFACE`) with the tool position and the
measured force for its fallback (:func:`environment_parameters`)."""


def force_parameters(nmpc: NmpcConfig, P: ModelParams, surface=None, tool=None,
                     force=None) -> np.ndarray:
    """The parameters of the force model ``nmpc.force_model`` (:data:`FORCE_PARAMETERS`)."""
    if nmpc.force_model not in FORCE_PARAMETERS:
        raise ValueError(f"nmpc.force_model: no force model {nmpc.force_model!r}; choose one "
                         f"of {sorted(FORCE_PARAMETERS)}")
    return FORCE_PARAMETERS[nmpc.force_model](nmpc, P, surface, tool, force)


def model_parameters(P: ModelParams, use_impedance: bool, force=(),
                     rotational=None) -> np.ndarray:
    """The parameter vector of the PAC (``use_impedance``) or tracking prediction model
    (:mod:`apc_drake.nmpc.models`) from the model's parameters and the force model's
    (:func:`force_parameters`; none for ``constant``); with ``rotational``, the (Jbar, D,
    K) diagonals of the rotational impedance, PAC's appends those of
    :mod:`apc_drake.nmpc.models.rotational`."""
    p = np.concatenate((hexarotor_model.parameter_vector(P), np.asarray(force, float)))
    if use_impedance:
        p = np.concatenate((p, P.K / P.M, P.D / P.M, 1.0 / P.M))
        if rotational is not None:
            J, D, K = rotational
            p = np.concatenate((p, K / J, D / J, 1.0 / J))
    return np.ascontiguousarray(p)


class OcpModel:
    """Discrete dynamics, residuals and bounds of the NMPC of eq. 6-8.

    Attributes ``nx`` (22 or 28; with ``impedance.rotational.enabled`` 25 or 37, see
    :mod:`apc_drake.nmpc.models.rotational`), ``N``, ``h``, and the 18 diagonal weights
    ``weights``.  ``robot_size``: the entries of the state the controller measures (22, or
    25 with the held torque); ``chi``: the impedance state's slice (6 or 12 entries),
    driven by the held entries ``held`` (f, or [f, tau]) through (Phi, Gamma).
    """

    def __init__(self, robot: RobotConfig, nmpc: NmpcConfig,
                 impedance: ImpedanceConfig | None = None, use_impedance: bool = False):
        self.robot = RobotModel.from_config(robot)
        self.nmpc = nmpc
        self.use_impedance = bool(use_impedance)
        self.P = ModelParams.from_config(self.robot, impedance)
        self.N = int(nmpc.num_intervals)
        self.h = float(nmpc.interval)
        self.rotational = bool(impedance is not None and impedance.rotational.enabled)
        self.robot_size = rotational_model.ROBOT_SIZE if self.rotational else X.size
        self.chi_size = rotational_model.CHI_SIZE if self.rotational else CHI.size
        self.held = (np.r_[np.arange(X.f.start, X.f.stop), np.arange(
            rotational_model.TAU.start, rotational_model.TAU.stop)] if self.rotational
            else np.arange(X.f.start, X.f.stop))
        self.nx = self.robot_size + (self.chi_size if self.use_impedance else 0)
        self.nu = NU
        # only meaningful with impedance
        self.chi = slice(self.robot_size, self.robot_size + self.chi_size)
        w = nmpc
        self.weights = np.repeat([w.weight_position, w.weight_velocity, w.weight_acceleration,
                                  w.weight_attitude, w.weight_angular_velocity,
                                  w.weight_angular_acceleration], 3).astype(float)
        self.active_rows = np.flatnonzero(self.weights > 0.0)
        # Impedance ODE (eq. 5) chi_dot = A chi + B f: one RK4 step of the linear ODE is
        # exactly chi+ = Phi chi + Gamma f.
        A, B = impedance_matrices(self.P)
        self.rotational_diagonals = None
        if self.rotational:
            # [delta, delta_dot, theta, theta_dot] driven by [f, tau]: block diagonal
            self.rotational_diagonals = impedance.rotational.diagonals()
            A_r, B_r = mass_spring_damper(*self.rotational_diagonals)
            A, B = scipy.linalg.block_diag(A, A_r), scipy.linalg.block_diag(B, B_r)
        self.A_chi, self.B_chi = A, B
        hA = self.h * A
        I6 = np.eye(self.chi_size)
        self.Phi = I6 + hA + hA @ hA / 2 + hA @ hA @ hA / 6 + hA @ hA @ hA @ hA / 24
        self.Gamma = self.h * (I6 + hA / 2 + hA @ hA / 6 + hA @ hA @ hA / 24) @ B
        # the prediction model, its derivatives generated (apc_drake.nmpc.models)
        rows = tuple(self.active_rows)
        self.force_model = nmpc.force_model
        if self.rotational:
            # the rotational models hold the measured force and torque (constant only)
            self.model = (rotational_model.pac_compiled if self.use_impedance
                          else rotational_model.tracking_compiled)(rows)
            force = np.zeros(0)
        else:
            self.model = PREDICTION_MODELS[prediction_model_name(self.use_impedance)].compiled(
                rows, self.force_model)
            force = force_parameters(nmpc, self.P)
        self.params = model_parameters(self.P, self.use_impedance, force,
                                       self.rotational_diagonals)
        start = hexarotor_model.parameter_vector(self.P).size
        self._force = slice(start, start + force.size)

    def exogenous_states(self) -> np.ndarray:
        """The state indices the inputs never reach: no input enters their dynamics, and
        no state that an input reaches does (from the structural nonzeros of the
        generated Jacobians ``df/dx``, ``df/du``).  With the ``constant`` and
        ``decaying`` force models these are the held force and torque and the impedance
        states: the QP eliminates them exactly (their deviations follow from ``e0``
        alone; :class:`apc_drake.nmpc.qp.MultipleShootingQpSolver`)."""
        m = self.model
        reached = np.zeros(self.nx, bool)
        reached[np.asarray(m.B_ROWS)] = True
        rows, cols = np.asarray(m.A_ROWS), np.asarray(m.A_COLS)
        while True:
            more = reached.copy()
            more[rows[reached[cols]]] = True
            if (more == reached).all():
                return np.flatnonzero(~reached)
            reached = more

    @property
    def uses_surface(self) -> bool:
        """Whether the prediction needs the estimated surface (:meth:`set_surface`)."""
        return self.force_model == "environment"

    def set_surface(self, surface, tool=None, force=None) -> None:
        """Give the ``environment`` force model the estimated surface (the
        :class:`apc_drake.sensing.surface.SurfaceEstimator`'s ``surface`` output),
        with the tool position and the measured force for the fallback on an estimate
        that is not credible (the held force): its parameters are written into
        :attr:`params` in place (see :func:`environment_parameters`)."""
        if not self.uses_surface:
            raise ValueError(f"set_surface: nmpc.force_model is {self.force_model!r}, "
                             "not environment")
        self.params[self._force] = force_parameters(self.nmpc, self.P, surface, tool, force)

    def predicted_force(self, Xs: np.ndarray) -> np.ndarray:
        """The contact force the prediction applies at each state (n, nx) -> (n, 3):
        the force state, or with ``environment`` the Kelvin-Voigt force of the surface
        (:mod:`apc_drake.nmpc.models.force`)."""
        Xs = np.atleast_2d(np.asarray(Xs, float))
        if not self.uses_surface:
            return np.array(Xs[:, X.f])
        n, c, k, d, eps = np.split(self.params[self._force], [3, 6, 7, 8])
        delta = (Xs[:, X.p] - c) @ n
        z = (k * delta + d * (Xs[:, X.v] @ n)) / (k * eps)
        phi = k * eps * np.logaddexp(0.0, z)
        gate = 0.5 * (1.0 + np.tanh(delta / eps / 2.0))
        return -np.outer(phi * gate, n)

    # ------------------------------------------------------------------ dynamics
    def step(self, Xs: np.ndarray, Us: np.ndarray, h: float | None = None) -> np.ndarray:
        """One RK4 step of the prediction model for each row, input held, of length
        ``h`` (default: one shooting interval): (n,nx),(n,6) -> (n,nx)."""
        Xs = np.ascontiguousarray(Xs, dtype=float)
        Xn = np.empty_like(Xs)
        unused = np.empty((1, 1, 1))
        self.model.rk4_steps(Xs, np.ascontiguousarray(Us, dtype=float),
                             self.h if h is None else float(h), self.params, False, Xn,
                             unused, unused)
        return Xn

    def jacobian_buffers(self):
        """Arrays for :meth:`step_and_jacobians` ``out=``: (Xn (N,nx), A (N,nx,nx),
        B (N,nx,6)) with the constant impedance blocks (eq. 5) filled in once."""
        N, nx = self.N, self.nx
        A = np.zeros((N, nx, nx))
        B = np.zeros((N, nx, NU))
        if self.use_impedance:
            A[:, self.chi, self.chi] = self.Phi
            A[:, self.chi, self.held] = self.Gamma
        return np.empty((N, nx)), A, B

    def step_and_jacobians(self, Xs: np.ndarray, Us: np.ndarray, out=None):
        """Step and its exact Jacobians: returns (Xn (n,nx), A (n,nx,nx), B (n,nx,6)).
        With ``out`` (from :meth:`jacobian_buffers`, n = N) the results are written into
        those arrays, which are returned (and overwritten by the next call)."""
        n = Xs.shape[0]
        Xn, A, B = out if out is not None else self.jacobian_buffers()
        if n != A.shape[0]:
            raise ValueError(f"step_and_jacobians: {n} nodes but buffers for {A.shape[0]}")
        self.model.rk4_steps(np.ascontiguousarray(Xs, dtype=float),
                             np.ascontiguousarray(Us, dtype=float), self.h, self.params, True,
                             Xn, A, B)
        return Xn, A, B

    # ------------------------------------------------------------------ residuals
    def residual_buffer(self, n: int) -> np.ndarray:
        """A zeroed (n, 18, nx) array for :meth:`residuals` ``C_out=``."""
        return np.zeros((n, RESIDUAL_SIZE, self.nx))

    def residuals(self, Xs: np.ndarray, refs: np.ndarray, jacobian: bool = False,
                  C_out: np.ndarray | None = None):
        """Eq. 8 residual at each node: (n,nx),(n,19) -> (n,18) [and (n,18,nx)].

        Generated from the model's equations (:mod:`apc_drake.nmpc.models`); only the
        rows the cost weights (``active_rows``) are computed, the others read 0.
        """
        Xs = np.ascontiguousarray(Xs, dtype=float)
        refs = np.ascontiguousarray(refs, dtype=float)
        n = Xs.shape[0]
        r = np.zeros((n, RESIDUAL_SIZE))
        # C's entries off the generated nonzeros stay zero (see codegen.residuals)
        C = C_out if C_out is not None else np.zeros((n, RESIDUAL_SIZE, self.nx))
        self.model.residuals(Xs, refs, self.params, r, C)
        return (r, C) if jacobian else r

    def cost(self, Xs: np.ndarray, refs: np.ndarray, Us: np.ndarray | None = None) -> float:
        """Eq. 7, sum over all nodes of ||residual||^2_Q, plus the input cost
        ``nmpc.input_weight * sum_k ||u_k||^2`` when the inputs ``Us`` are given."""
        r = self.residuals(Xs, refs)
        cost = float(np.sum(self.weights * r * r))
        if Us is not None:
            cost += float(self.nmpc.input_weight * np.sum(np.square(Us)))
        return cost

    # ------------------------------------------------------------------ bounds
    def thrust_bounds(self) -> tuple[float, float]:
        return self.robot.thrust_min, self.robot.thrust_max

    def rate_bounds(self, gammas: np.ndarray):
        """Thrust-rate bounds (eq. 6g) at the node thrusts (n,6) -> two (n,6) arrays."""
        return self.robot.thrust_rate_bounds(gammas)

    def impedance_transition(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact (Phi, Gamma) of eq. 5 over ``dt`` (held force): chi(t+dt) = Phi chi + Gamma f
        (with the rotational impedance: chi of 12, driven by [f, tau])."""
        n, m = self.B_chi.shape
        M = np.zeros((n + m, n + m))
        M[:n, :n] = self.A_chi
        M[:n, n:] = self.B_chi
        E = scipy.linalg.expm(M * dt)
        return E[:n, :n], E[:n, n:]

"""Typed configuration for apc_drake: one :class:`Scenario` tree of dataclasses.

Every parameter of the robot, the impedance, the NMPC, the sensors and the
simulation lives here, with its unit.  A scenario is read from YAML with
``pydrake.common.yaml.yaml_load_typed`` (unknown keys are an error), can be
overridden from the command line with YAML snippets, is validated by
:func:`validate` (every error names the offending field), and is written back
next to every result with :func:`dump_scenario`.

Defaults are the paper's (Table I for the robot, Table II for the NMPC weights); where
the paper is silent, each default says where its value comes from.  Every field is
listed, with its range and meaning, in ``docs/scenario_fields.md`` (``apc fields``).
"""


import dataclasses as dc
import math
import re
import typing
from pathlib import Path

import numpy as np
from pydrake.common import schema
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed
from pydrake.multibody.plant import MultibodyPlantConfig
from pydrake.systems.analysis import GetIntegrationSchemes, SimulatorConfig
from pydrake.visualization import VisualizationConfig

from apc_drake import yamlcheck

GRAVITY = 9.81
"""Gravitational acceleration used everywhere (m/s^2); matches MultibodyPlant's default."""


class ConfigError(ValueError):
    """A scenario field has a bad value.  :attr:`path` is the field's dotted path, given
    by the rule that raised it (the message starts with it too); :func:`load_scenario`
    adds where the value came from."""

    def __init__(self, message: str, path: str = ""):
        super().__init__(message)
        self.path = path


def ranged(default, low: float, high: float, unit: str, magnitude: bool = False,
           zero_unused: bool = False):
    """A dataclass field with its physical range ``[low, high]`` in ``unit``, checked by
    :func:`check_ranges` (every element of a list field; with ``magnitude`` the absolute
    value; with ``zero_unused`` the value 0, which means "not used" or "the model's
    value", is also allowed).  The range is part of the field's documentation:
    :func:`field_range` reads it back."""
    meta = {"range": (float(low), float(high)), "unit": unit, "magnitude": magnitude,
            "zero_unused": zero_unused}
    if isinstance(default, list):
        return dc.field(default_factory=lambda d=tuple(default): list(d), metadata=meta)
    return dc.field(default=default, metadata=meta)


def field_range(cls, name: str) -> dict | None:
    """The physical range of field ``name`` of config dataclass ``cls`` (see
    :func:`ranged`), or None if it has none."""
    for f in dc.fields(cls):
        if f.name == name:
            return dict(f.metadata) if "range" in f.metadata else None
    raise KeyError(name)


def check_ranges(obj, path: str = "") -> None:
    """Raise :class:`ConfigError` naming the field if any ranged field of the config tree
    ``obj`` (see :func:`ranged`) is outside its physical range."""
    if not dc.is_dataclass(obj):
        return
    for f in dc.fields(obj):
        value = getattr(obj, f.name)
        where = f"{path}.{f.name}" if path else f.name
        meta = f.metadata
        if "range" not in meta:
            if dc.is_dataclass(value):
                check_ranges(value, where)
            continue
        low, high = meta["range"]
        for v in (value if isinstance(value, list) else [value]):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                continue                      # types are checked by the loader
            x = abs(v) if meta["magnitude"] else v
            if meta["zero_unused"] and v == 0:
                continue
            if not low <= x <= high:
                what = "|value|" if meta["magnitude"] else "value"
                zero = " or 0" if meta["zero_unused"] else ""
                raise ConfigError(f"{where}: {what} must be in [{low:g}, {high:g}] "
                                  f"{meta['unit']}{zero} (its physical range), got "
                                  f"{value!r}", where)


@dc.dataclass
class RobotConfig:
    """The fully actuated hexarotor with its rigid tool (paper Table I), as the
    controllers model it.

    ``mass`` and ``inertia`` are those of the whole robot (body + tool tip) about
    the body origin, which is the centre of mass.  Rotor ``i`` (i = 0..5) sits at
    azimuth ``i * 60 deg`` on an arm of ``arm_length``, tilted by
    ``(-1)^i * tilt_deg`` about its own arm axis.

    The simulated plant takes its mass properties and tool geometry from its SDFormat
    model (``simulation.robot_model``); building the station checks that they agree
    with ``mass``, ``inertia`` and ``tool_offset`` here.  Derived physics (allocation,
    thrust limits, hover thrusts, rate bounds) is in
    :class:`apc_drake.hexarotor.allocation.RobotModel`.
    """

    mass: float = ranged(2.8, 0.05, 200.0, "kg")
    """Total mass (kg)."""
    inertia: list[float] = ranged([0.115, 0.114, 0.194], 1e-5, 100.0, "kg m^2")
    """Principal moments of inertia about the body origin, body axes (kg m^2)."""
    arm_length: float = ranged(0.35, 0.02, 5.0, "m")
    """Distance from the body origin to each rotor centre (m)."""
    tilt_deg: float = 20.0
    """Magnitude of the alternating rotor tilt about the arm axis (deg)."""
    thrust_coefficient: float = ranged(11.75e-4, 1e-7, 1.0, "N/Hz^2")
    """c_t: thrust = c_t w^2 with w in Hz (N/Hz^2)."""
    drag_coefficient: float = ranged(2.388e-5, 1e-9, 0.1, "N m/Hz^2")
    """c_d: drag torque = c_d w^2 (N m/Hz^2)."""
    rotor_speed_min: float = ranged(16.0, 0.1, 2000.0, "Hz")
    """Minimum rotor speed (Hz)."""
    rotor_speed_max: float = ranged(110.0, 1.0, 5000.0, "Hz")
    """Maximum rotor speed (Hz)."""
    thrust_rate_limits: list[float] = ranged([-20.0, 25.0], 0.01, 1e5, "N/s", magnitude=True)
    """Constant per-rotor thrust-rate bounds [min, max] (N/s); used when
    ``rotor_acceleration_limits`` is empty."""
    rotor_acceleration_limits: list[float] = ranged([], 0.1, 1e7, "Hz/s", magnitude=True)
    """Optional rotor acceleration bounds [min, max] (Hz/s).  When given, the
    thrust-rate bounds depend on the thrust: d(gamma)/dt = 2 sqrt(c_t gamma) dw/dt."""
    tool_offset: list[float] = ranged([0.4, 0.0, 0.0], 0.0, 5.0, "m", magnitude=True)
    """o_BE: end-effector (tool tip, FT sensor frame E) position in body frame B (m)."""

    def check(self) -> None:
        """The rules of this section that its ranges do not state."""
        for name in ("mass", "arm_length", "thrust_coefficient", "drag_coefficient",
                     "rotor_speed_min", "rotor_speed_max"):
            _positive(f"robot.{name}", getattr(self, name))
        _length("robot.inertia", self.inertia, 3)
        _positive("robot.inertia", self.inertia)
        _length("robot.tool_offset", self.tool_offset, 3)
        if not np.all(np.isfinite(self.tool_offset)):
            raise ConfigError(f"robot.tool_offset: must be finite, got {self.tool_offset!r}",
                              "robot.tool_offset")
        if not 0.0 <= self.tilt_deg < 60.0:
            raise ConfigError(f"robot.tilt_deg: must be in [0, 60) deg, got {self.tilt_deg}",
                              "robot.tilt_deg")
        if self.rotor_speed_max <= self.rotor_speed_min:
            raise ConfigError("robot.rotor_speed_max: must exceed robot.rotor_speed_min "
                              f"({self.rotor_speed_max} <= {self.rotor_speed_min})", "robot.rotor_speed_max")
        Ix, Iy, Iz = self.inertia
        if Ix + Iy < Iz or Iy + Iz < Ix or Ix + Iz < Iy:
            raise ConfigError(f"robot.inertia: violates the triangle inequality: {self.inertia}",
                              "robot.inertia")
        _length("robot.thrust_rate_limits", self.thrust_rate_limits, 2)
        lo, hi = self.thrust_rate_limits
        if not (lo < 0.0 < hi):
            raise ConfigError(f"robot.thrust_rate_limits: need min < 0 < max, got {self.thrust_rate_limits}",
                              "robot.thrust_rate_limits")
        if self.rotor_acceleration_limits:
            _length("robot.rotor_acceleration_limits", self.rotor_acceleration_limits, 2)
            lo, hi = self.rotor_acceleration_limits
            if not (lo < 0.0 < hi):
                raise ConfigError("robot.rotor_acceleration_limits: need min < 0 < max, "
                                  f"got {self.rotor_acceleration_limits}",
                                  "robot.rotor_acceleration_limits")


@dc.dataclass
class RotationalImpedanceConfig:
    """Desired rotational mass-spring-damper about the tool frame E's axes, diagonal:
    ``Jbar theta_ddot + D theta_dot + K theta = tau_E``, with ``tau_E`` the measured torque
    of the environment on the tool tip about E, in E, and ``theta`` the rotation vector of
    the commanded attitude away from the reference, in E: the reference attitude becomes
    ``q_r ⊗ exp(theta / 2)`` (see ``docs/rotational_impedance.md``).  E is aligned with the
    body frame B, so these are the body axes; the tool tip E is the point the rotation is
    about (the NMPC tracks the tip's position).

    Either give ``inertia``, ``damping``, ``stiffness`` directly (3 entries each), or
    leave them empty and give ``apparent_inertia``, ``natural_frequency`` and
    ``damping_ratio`` (the analogue of eq. 11: k = Jbar w_n^2, d = 2 zeta sqrt(k Jbar)).
    Off by default: the attitude is then tracked and a torque on the tool is a
    disturbance, as in the paper."""

    enabled: bool = False
    """Shape the response to the tool torque (PAC's prediction, the baseline's admittance
    filter)."""
    inertia: list[float] = ranged([0.5, 0.5, 0.5], 1e-4, 1e3, "kg m^2")
    """Jbar diagonal (kg m^2), about E's axes.  The default is near the robot's inertia
    about E for pitch and yaw (0.115 + 2.8 * 0.4^2 = 0.56 kg m^2)."""
    damping: list[float] = ranged([2.0, 2.0, 2.0], 1e-4, 1e4, "N m s/rad")
    """D diagonal (N m s/rad)."""
    stiffness: list[float] = ranged([2.0, 2.0, 2.0], 1e-4, 1e5, "N m/rad")
    """K diagonal (N m/rad); with the defaults w_n = 2 rad/s, critically damped."""
    apparent_inertia: float = ranged(0.0, 1e-4, 1e3, "kg m^2", zero_unused=True)
    """Jbar (kg m^2) of the design form; used only when ``inertia`` is empty."""
    natural_frequency: float = ranged(2.0, 1e-3, 1e3, "rad/s")
    """w_n (rad/s) of the design form."""
    damping_ratio: float = ranged(1.0, 1e-3, 100.0, "-")
    """zeta (-) of the design form."""

    @staticmethod
    def from_design(apparent_inertia: float, natural_frequency: float,
                    damping_ratio: float, enabled: bool = True) -> "RotationalImpedanceConfig":
        """A rotational impedance given by its design parameters."""
        return RotationalImpedanceConfig(enabled=enabled, inertia=[], damping=[],
                                         stiffness=[], apparent_inertia=apparent_inertia,
                                         natural_frequency=natural_frequency,
                                         damping_ratio=damping_ratio)

    def diagonals(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Jbar, D, K), each of length 3: as given, or from the design form."""
        if self.inertia:
            return (np.array(self.inertia, float), np.array(self.damping, float),
                    np.array(self.stiffness, float))
        J, wn, zeta = self.apparent_inertia, self.natural_frequency, self.damping_ratio
        k = J * wn ** 2
        return np.full(3, float(J)), np.full(3, 2.0 * zeta * math.sqrt(k * J)), np.full(3, k)

    def check(self) -> None:
        """Either the diagonals or the design parameters, all positive."""
        if self.inertia or self.damping or self.stiffness:
            for name in ("inertia", "damping", "stiffness"):
                _length(f"impedance.rotational.{name}", getattr(self, name), 3)
                _positive(f"impedance.rotational.{name}", getattr(self, name))
        else:
            for name in ("apparent_inertia", "natural_frequency", "damping_ratio"):
                _positive(f"impedance.rotational.{name}", getattr(self, name))


@dc.dataclass
class ImpedanceConfig:
    """Desired translational mass-spring-damper (eq. 5), diagonal, in world axes.

    Either give ``mass``, ``damping``, ``stiffness`` directly (3 entries each), or
    leave them empty and give ``apparent_mass``, ``natural_frequency`` and
    ``damping_ratio`` (eq. 11: k = mbar w_n^2, d = 2 zeta sqrt(k mbar); see
    :func:`apc_drake.hexarotor.model.impedance_diagonals`).
    """

    mass: list[float] = ranged([2.8, 2.8, 2.8], 1e-3, 1e4, "kg")
    """M diagonal (kg)."""
    damping: list[float] = ranged([11.2, 11.2, 11.2], 1e-3, 1e6, "N s/m")
    """D diagonal (N s/m)."""
    stiffness: list[float] = ranged([11.2, 11.2, 11.2], 1e-3, 1e7, "N/m")
    """K diagonal (N/m)."""
    apparent_mass: float = ranged(0.0, 1e-3, 1e4, "kg", zero_unused=True)
    """mbar (kg) for eq. 11; used only when ``mass`` is empty."""
    natural_frequency: float = ranged(2.0, 1e-3, 1e3, "rad/s")
    """w_n (rad/s) for eq. 11."""
    damping_ratio: float = ranged(1.0, 1e-3, 100.0, "-")
    """zeta (-) for eq. 11."""
    rotational: RotationalImpedanceConfig = dc.field(
        default_factory=RotationalImpedanceConfig)
    """The rotational impedance about the tool frame (off by default)."""

    @staticmethod
    def from_design(apparent_mass: float, natural_frequency: float,
                    damping_ratio: float) -> "ImpedanceConfig":
        """An impedance given by eq. 11 design parameters."""
        return ImpedanceConfig(mass=[], damping=[], stiffness=[],
                               apparent_mass=apparent_mass,
                               natural_frequency=natural_frequency,
                               damping_ratio=damping_ratio)

    def check(self) -> None:
        """Either the diagonals or the eq. 11 design parameters, all positive."""
        if self.mass or self.damping or self.stiffness:
            for name in ("mass", "damping", "stiffness"):
                _length(f"impedance.{name}", getattr(self, name), 3)
                _positive(f"impedance.{name}", getattr(self, name))
        else:
            for name in ("apparent_mass", "natural_frequency", "damping_ratio"):
                _positive(f"impedance.{name}", getattr(self, name))

    def rotational_enabled(self) -> bool:
        """Whether the rotational impedance is on."""
        return bool(self.rotational.enabled)


@dc.dataclass
class NmpcConfig:
    """The NMPC of eq. 6-8 and its real-time-iteration solver."""

    horizon: float = 1.5
    """t_h (s)."""
    num_intervals: int = 15
    """N shooting intervals (one RK4 step each)."""
    rate: float = 250.0
    """Controller rate (Hz)."""
    weight_position: float = 50.0
    """Q diagonal of the position error rows of eq. 8 (the same for x, y, z)."""
    weight_velocity: float = 50.0
    """Q diagonal of the velocity error rows."""
    weight_acceleration: float = 0.0
    """Q diagonal of the acceleration error rows (0: eq. 8 as the paper runs it)."""
    weight_attitude: float = 5.0e5
    """Q diagonal of the attitude error rows (q ⊖ q_r, rad)."""
    weight_angular_velocity: float = 1.0
    """Q diagonal of the angular velocity error rows."""
    weight_angular_acceleration: float = 0.0
    """Q diagonal of the angular acceleration error rows."""
    input_weight: float = 1.0e-6
    """R_u: an input cost R_u ||u_k||^2 on the thrust rates at every shooting node
    ((N/s)^-2).  A small, explicit deviation from eq. 7 (which has no input cost): it
    keeps the QP's stage Hessians rho I + B' P B positive definite.  0 is allowed (they
    are then positive definite only through the dynamics; the solver reports a step
    where one is not)."""
    qp_max_iter: int = 500
    """Iteration cap of the QP's active-set method (apc_drake.nmpc.qp; each iteration adds
    or drops one bound).  A step that reaches it applies its last iterate, which
    satisfies every bound, and is counted as inaccurate."""
    qp_interior_iterations: int = 14
    """Iterations of the QP's interior-point stage (apc_drake.nmpc.interior), run when the
    previous step's working set is not the solution: a Mehrotra predictor-corrector
    method on the same Riccati recursion whose suggested working set (the bounds whose
    multiplier exceeds their slack) starts the active-set method, which makes the
    solution exact.  It bounds the work of a step whose active set changed a lot (on
    the 1475 such QPs of a saturated-cell and a wall-push run: at most 4 active-set
    iterations after it, against up to 152 from the hot start alone).  0: no such
    stage (the active-set method from the hot start alone, as before round 8)."""
    max_consecutive_failures: int = 5
    """After this many failed QPs in a row the warm start is reset."""
    step_budget: typing.Optional[float] = None
    """Deadline of every control step (s, > 0): a step whose measured wall-clock time
    (shift, RTI step, bookkeeping) exceeds it is over its deadline and counted in the
    run metric ``steps_over_period``.  Unset: the control period ``1 / rate``."""
    deadline_fallback: bool = False
    """``true``: the QP is stopped so that the step ends by its deadline, as a real-time
    controller's must: it stops ``deadline_reserve`` before the end of the budget and
    the step applies its last point (within every bound; the next step's QP goes on
    from its working set), and a step over its deadline whose QP was not stopped (late
    for work before the QP, or a stall) discards its late result and applies the
    shifted previous solution made feasible (:mod:`apc_drake.nmpc.rti`); either way the
    step's status is ``deadline_fallback``, counted in ``deadline_fallbacks``.  A step
    over its budget (a stopped QP's included, when the work after it outlasts the
    reserve) is counted in ``steps_over_period``.  ``false`` (default): over-deadline
    steps are counted only and their result applied, so runs stay deterministic (the
    decision depends on the machine)."""
    deadline_reserve: float = 0.0006
    """With ``deadline_fallback``: the end of the budget kept for the work after the QP
    (s, >= 0): the trajectory update, the command and the memory: 0.1-0.14 ms median
    (0.18-0.23 ms with the machine in its slow state) and up to 0.5 ms in most
    saturated-cell runs, 0.6-0.77 ms in a stall (docs/nmpc.md, Deadlines).  The QP
    stops when one more iteration, as long as its longest so far (before the first, the
    step's unconstrained solve), would end later than ``budget - deadline_reserve``
    after the step's start (at once when the reserve is the whole budget or more)."""
    solve_time_as_delay: bool = False
    """``true``: each step's measured wall-clock time (at most the control period) is
    fed back as its control delay: the plant keeps the previous command until then.
    ``false`` (default): the command acts from the instant of the update (runs stay
    deterministic)."""
    force_model: str = "constant"
    """How the prediction carries the contact force over the horizon
    (:mod:`apc_drake.nmpc.models.force`), in both controllers' prediction models (PAC's
    and the baseline's tracking NMPC; the baseline's admittance filter only ever sees
    the measured force): ``constant`` (the paper's: the measured force held),
    ``decaying`` (the measured force relaxing to zero with ``force_time_constant``) or
    ``environment`` (the force of the Kelvin-Voigt surface estimated by the
    ``surface_estimator`` at the predicted tool state; the estimator is then part of
    the loop whatever ``surface_estimator.enabled`` says).  ``environment`` is not safe
    on a robot the model does not match: in the wall Monte Carlo 7 of 30 PAC runs with
    it crashed or strayed, where the surface estimate collapsed (docs/force_models.md);
    ``decaying`` had the lowest steady force std there and no failure."""
    force_time_constant: float = ranged(0.1, 1e-3, 1e3, "s")
    """``decaying``: the time constant tau of ``f(t) = f_0 exp(-t / tau)`` (s).  The
    default is one shooting interval of the shipped NMPC (1.5 s / 15): the fastest
    decay the shooting grid represents (one RK4 step per interval is accurate to 2 % at
    h / tau = 1), i.e. a measured force is trusted for about one interval.  Must be at
    least ``nmpc.interval / 2.5`` (beyond h / tau = 2.785 one RK4 step amplifies)."""
    contact_omega_h: float = ranged(1.0, 0.05, 2.5, "-")
    """``environment``: the largest ``h sqrt(k / m)`` of the predicted contact (``h`` the
    shooting interval, ``m`` the robot mass): the stiffness the prediction uses is the
    estimated one capped at ``m (contact_omega_h / h)^2`` and its damping scaled with it
    (the estimated relaxation time ``d / k`` kept), because one RK4 step per interval
    diverges on a contact oscillation with ``h omega`` beyond 2.83.  At 1 (default) RK4's
    amplitude and phase errors on the contact oscillation are below 1 % per interval:
    280 N/m for the shipped robot and horizon, where the tool tip is 2e4 N/m.  The
    damping is capped alike, at ``m contact_omega_h / h`` (28 N s/m; an overdamped
    contact decays at ``d / m``, which RK4 amplifies beyond ``h d / m`` = 2.79)."""
    contact_smoothing: float = ranged(0.3, 1e-4, 100.0, "N")
    """``environment``: the largest departure of the predicted (smooth) contact force from
    the exact Kelvin-Voigt force, ``k eps ln 2`` (N), which sets the smoothing width
    ``eps`` of the softplus (:mod:`apc_drake.nmpc.models.force`).  Default: the
    surface estimator's force noise (``surface_estimator.force_noise``), a difference the
    force sensor does not resolve; 1.5 mm of width at 280 N/m."""

    @property
    def interval(self) -> float:
        """Shooting interval length (s)."""
        return self.horizon / self.num_intervals

    def check(self) -> None:
        """The rules of this section that its ranges do not state."""
        _positive("nmpc.horizon", self.horizon)
        if self.num_intervals < 1:
            raise ConfigError(f"nmpc.num_intervals: must be >= 1, got {self.num_intervals}",
                              "nmpc.num_intervals")
        _positive("nmpc.rate", self.rate)
        steps = self.interval * self.rate
        if abs(steps - round(steps)) > 1e-9:
            raise ConfigError(
                f"nmpc.horizon: the shooting interval nmpc.horizon / nmpc.num_intervals = "
                f"{self.interval:g} s is not a whole number of control periods (1 / nmpc.rate = "
                f"{1.0 / self.rate:g} s)", "nmpc.horizon")
        for name in ("weight_position", "weight_velocity", "weight_acceleration", "weight_attitude",
                     "weight_angular_velocity", "weight_angular_acceleration"):
            w = getattr(self, name)
            if not (np.isfinite(w) and w >= 0):
                raise ConfigError(f"nmpc.{name}: must be finite and >= 0, got {w}", f"nmpc.{name}")
        if not (np.isfinite(self.input_weight) and self.input_weight >= 0):
            raise ConfigError(f"nmpc.input_weight: must be finite and >= 0, got {self.input_weight}",
                              "nmpc.input_weight")
        if not 1 <= self.qp_max_iter <= 100000:
            raise ConfigError(f"nmpc.qp_max_iter: must be in [1, 100000], got {self.qp_max_iter}",
                              "nmpc.qp_max_iter")
        if not 0 <= self.qp_interior_iterations <= 1000:
            raise ConfigError(f"nmpc.qp_interior_iterations: must be in [0, 1000], got "
                              f"{self.qp_interior_iterations}", "nmpc.qp_interior_iterations")
        _at_least("nmpc.max_consecutive_failures", self.max_consecutive_failures, 1)
        if self.step_budget is not None:
            _positive("nmpc.step_budget", self.step_budget)
        if not (np.isfinite(self.deadline_reserve) and self.deadline_reserve >= 0):
            raise ConfigError(f"nmpc.deadline_reserve: must be finite and >= 0, got "
                              f"{self.deadline_reserve}", "nmpc.deadline_reserve")
        _one_of("nmpc.force_model", self.force_model, FORCE_MODELS)
        if self.force_model == "decaying" and self.interval / self.force_time_constant > 2.5:
            raise ConfigError(f"nmpc.force_time_constant: must be at least nmpc.interval / "
                              f"2.5 = {self.interval / 2.5:g} s with force_model decaying (one "
                              f"RK4 step per interval amplifies beyond h / tau = 2.785), got "
                              f"{self.force_time_constant:g}", "nmpc.force_time_constant")


@dc.dataclass
class ReferenceConfig:
    """The motion reference of the tool tip E (world frame), at fixed level attitude.

    ``waypoints`` are ``[t, x, y, z]`` rows with increasing t (s, m).  Between two
    consecutive waypoints the position follows a quintic (rest-to-rest) blend, so
    velocity and acceleration are continuous; before the first and after the last it
    holds.  Empty: hover at the initial tool-tip position.
    """

    waypoints: list[list[float]] = dc.field(default_factory=list)
    """``[t, x, y, z]`` rows (s, m), t increasing from 0; empty: hold the start."""
    yaw_deg: float = 0.0
    """Yaw of the reference attitude (deg, about z_W); roll and pitch are 0."""

    def check(self) -> None:
        """Waypoints: four finite numbers each, times from 0, increasing."""
        last_t = -np.inf
        for i, wp in enumerate(self.waypoints):
            if len(wp) != 4 or not np.all(np.isfinite(wp)):
                raise ConfigError(f"reference.waypoints[{i}]: needs 4 finite numbers [t, x, y, z], "
                                  f"got {wp!r}", f"reference.waypoints[{i}]")
            if wp[0] < 0.0:
                raise ConfigError(f"reference.waypoints[{i}]: times count from the start of the "
                                  f"run and must be >= 0, got t = {wp[0]}", "reference.waypoints")
            if wp[0] <= last_t:
                raise ConfigError(f"reference.waypoints[{i}]: times must increase, got t = {wp[0]}",
                                  f"reference.waypoints[{i}]")
            last_t = wp[0]


@dc.dataclass
class ExternalForceConfig:
    """A force on the tool tip E, in W, applied between ``start`` and ``end`` (s)."""

    enabled: bool = False
    """Apply the force (otherwise none)."""
    force: list[float] = dc.field(default_factory=lambda: [-4.0, 0.0, 0.0])
    """N, in W."""
    torque: list[float] = ranged([0.0, 0.0, 0.0], 0.0, 100.0, "N m", magnitude=True)
    """A torque on the tool tip about E, in E (N m), applied with the force, over the same
    interval; zero by default."""
    start: float = 5.0
    """When the force starts (s from the start of the run)."""
    end: float = 20.0
    """When it ends (s, >= start)."""

    def check(self) -> None:
        """A force and a torque of three finite numbers each, over a window from 0 on."""
        _length("external_force.torque", self.torque, 3)
        _length("external_force.force", self.force, 3)
        if not np.all(np.isfinite(self.force)):
            raise ConfigError(f"external_force.force: must be finite, got {self.force!r}",
                              "external_force.force")
        if self.enabled and self.start < 0.0:
            raise ConfigError(f"external_force.start: times count from the start of the run "
                              f"and must be >= 0, got {self.start}", "external_force.start")
        if self.enabled and self.end < self.start:
            raise ConfigError(f"external_force.end: must be >= external_force.start "
                              f"({self.end} < {self.start})", "external_force.end")
        if self.enabled and 0.0 < self.end - self.start < PULSE_RESOLUTION:
            raise ConfigError(f"external_force.end: the pulse must last at least "
                              f"{PULSE_RESOLUTION:g} s or not at all (end = external_force.start), "
                              f"got {self.end - self.start:g} s", "external_force.end")
        if self.enabled and 0.0 < self.start < PULSE_RESOLUTION:
            raise ConfigError(f"external_force.start: must be 0 or at least {PULSE_RESOLUTION:g} "
                              f"s, got {self.start:g}", "external_force.start")


@dc.dataclass
class WallConfig:
    """A rigid wall with its face normal along -x_W (the robot pushes towards +x)."""

    enabled: bool = False
    """Add the wall to the world (otherwise free flight)."""
    face_x: float = 1.0
    """World x of the wall face (m)."""
    tip_stiffness: float = ranged(0.0, 1.0, 1e9, "N/m", zero_unused=True)
    """Point-contact stiffness of the tool tip (N/m); 0 keeps the model's value
    (``models/hexarotor.sdf``: 2e4).  The wall is 50x stiffer, so the pair's compliance
    is the tip's."""
    tilt_deg: float = ranged(0.0, 0.0, 45.0, "deg", magnitude=True)
    """The wall turned about the world y axis through ``[face_x, 0, tilt_height]``:
    positive turns its face upward (the face at height z is at
    ``x = face_x + (z - tilt_height) tan(tilt)``, its normal into the wall
    ``[cos, 0, -sin]``); see :func:`wall_normal`."""
    tilt_height: float = ranged(1.0, 0.0, 100.0, "m")
    """Height of the tilt axis (m): the tool's height in the shipped scenarios, so that the
    contact point stays where the untilted wall has it."""
    tip_relaxation_time: float = ranged(0.0, 1e-5, 1.0, "s", zero_unused=True)
    """SAP relaxation time of the tool tip (s), its contact dissipation (the pair's is
    the sum of both, the wall's is 2 ms); 0 keeps the model's 2 ms.  Larger is more
    dissipative: see ``tests/test_wall.py`` for the restitution each gives."""


    def check(self) -> None:
        """The tip's contact overrides (0: the model's value)."""
        if not (np.isfinite(self.tip_stiffness) and 0.0 <= self.tip_stiffness <= 1e9):
            raise ConfigError(f"wall.tip_stiffness: must be in [0, 1e9] N/m (0: the model's "
                              f"value), got {self.tip_stiffness}", "wall.tip_stiffness")
        if not (np.isfinite(self.tip_relaxation_time) and 0.0 <= self.tip_relaxation_time <= 1.0):
            raise ConfigError(f"wall.tip_relaxation_time: must be in [0, 1] s (0: the model's "
                              f"value), got {self.tip_relaxation_time}", "wall.tip_relaxation_time")


@dc.dataclass
class SurfaceEstimatorConfig:
    """Online estimate of the contact surface as a Kelvin-Voigt plane
    (:class:`apc_drake.sensing.surface.SurfaceEstimator`): normal ``n`` (into the
    surface), offset ``s`` along it, stiffness ``k`` and damping ``d``, such that the
    force on the tool is ``-n max(0, k (n.p - s) + d n.v)`` while ``n.p > s``.  Fitted by
    recursive least squares with forgetting from the contact force the controller reads
    and its tool-tip state; updated only in contact and only when the motion since the
    last update excites the fit.  Off by default; when on, its output is logged as
    ``surface_estimate`` whatever the controller does."""

    enabled: bool = False
    """Run the estimator and log its estimate."""
    rate: float = ranged(250.0, 1.0, 1e4, "Hz")
    """Update rate (the controller's by default)."""
    normal: list[float] = ranged([1.0, 0.0, 0.0], 0.0, 1.0, "-", magnitude=True)
    """Prior surface normal into the surface, in W (normalized)."""
    point: list[float] = dc.field(default_factory=list)
    """A point of the prior surface in W (m); empty: ``[wall.face_x, 0, 0]``."""
    stiffness: float = ranged(2.0e4, 1.0, 1e9, "N/m")
    """Prior stiffness: the tool tip's point-contact stiffness in ``models/hexarotor.sdf``
    (the wall is 50x stiffer, so the pair's compliance is the tip's)."""
    damping: float = ranged(80.0, 0.0, 1e6, "N s/m")
    """Prior damping: stiffness times the pair's SAP relaxation time (2 ms tip + 2 ms
    wall, see ``wall.tip_relaxation_time``)."""
    position_std: float = ranged(0.05, 1e-5, 10.0, "m")
    """Prior standard deviation of the surface offset."""
    stiffness_std: float = ranged(2.0e4, 1e-3, 1e9, "N/m")
    """Prior standard deviation of the stiffness."""
    damping_std: float = ranged(100.0, 1e-3, 1e6, "N s/m")
    """Prior standard deviation of the damping."""
    force_noise: float = ranged(0.3, 1e-4, 100.0, "N")
    """Standard deviation of the normal-force residual (sensor noise after the filter plus
    what the plane model misses)."""
    forgetting_factor: float = ranged(0.995, 0.5, 1.0, "-")
    """RLS forgetting per accepted update (1: none); the covariance is capped at its prior
    so that it cannot wind up."""
    contact_force: float = ranged(1.0, 0.0, 1e4, "N")
    """In contact while the force magnitude exceeds this (above the FT deadband)."""
    min_displacement: float = ranged(2.0e-4, 0.0, 1.0, "m")
    """Excitation check: an update needs the penetration to have moved this much since
    the last accepted update, or a normal speed above ``min_speed``."""
    min_speed: float = ranged(5.0e-3, 0.0, 10.0, "m/s")
    """Excitation check: the normal speed that counts as motion (see ``min_displacement``)."""
    normal_time_constant: float = ranged(0.2, 1e-4, 100.0, "s")
    """Low-pass time constant of the normal estimate (from the force direction)."""
    state_noise: list[float] = ranged([2.0e-4, 2.0e-3], 0.0, 10.0, "m, m/s")
    """With ``estimation: ukf``: standard deviations of the estimated tool-tip position
    and velocity along the normal (measured on the shipped wall push: 0.19 mm and
    1.9 mm/s).  The fit's residual variance is ``force_noise^2 + (k sigma_p)^2 +
    (d sigma_v)^2``, so that the estimate's noise, comparable to the sub-millimetre
    penetrations of a steady push, weighs the data down instead of biasing ``k`` to
    small values (errors in variables)."""
    align_with_force_path: bool = True
    """With ``estimation: ukf``, pass the tool state through the same Butterworth filter
    as the force before the fit (the model is linear in its parameters, so filtering both
    sides keeps it exact), and use a sample only once contact has lasted four force-path
    delays (:func:`apc_drake.sensing.ft.force_path_delay`: 4 x 23.5 ms with the defaults
    and 1 ms latency): the filtered force of an impact outlasts the contact."""

    def check(self) -> None:
        """A prior normal with a direction, a prior point of three numbers."""
        _length("surface_estimator.normal", self.normal, 3)
        if float(np.linalg.norm(self.normal)) < 0.5:
            raise ConfigError(f"surface_estimator.normal: needs a direction (length near 1), got "
                              f"{self.normal}", "surface_estimator.normal")
        if self.point:
            _length("surface_estimator.point", self.point, 3)


@dc.dataclass
class ImuConfig:
    """IMU (gyroscope + accelerometer) at the body origin, axes of B.

    Defaults: a flight-controller MEMS IMU (Bosch BMI088 class) with the noise densities
    raised about 3x for rotor vibration.
    """

    rate: float = ranged(500.0, 1.0, 1e5, "Hz")
    """Sample rate (Hz)."""
    gyro_noise_density: float = ranged(5.0e-4, 0.0, 1.0, "rad/s/sqrt(Hz)")
    """rad/s/sqrt(Hz)."""
    accel_noise_density: float = ranged(5.0e-3, 0.0, 10.0, "m/s^2/sqrt(Hz)")
    """m/s^2/sqrt(Hz)."""
    gyro_bias_random_walk: float = ranged(2.0e-5, 0.0, 1.0, "rad/s^2/sqrt(Hz)")
    """rad/s^2/sqrt(Hz)."""
    accel_bias_random_walk: float = ranged(2.0e-4, 0.0, 10.0, "m/s^3/sqrt(Hz)")
    """m/s^3/sqrt(Hz)."""
    gyro_bias_initial: float = ranged(0.005, 0.0, 1.0, "rad/s")
    """Standard deviation of the initial gyro bias per axis (rad/s)."""
    accel_bias_initial: float = ranged(0.05, 0.0, 10.0, "m/s^2")
    """Standard deviation of the initial accelerometer bias per axis (m/s^2)."""
    faults: list[list[float]] = dc.field(default_factory=list)
    """[start, end] windows (s) in which every IMU sample is NaN (a failed sensor or
    link, for robustness tests); the estimator skips those samples."""


@dc.dataclass
class MocapConfig:
    """Motion capture of the body pose."""

    rate: float = ranged(150.0, 1.0, 1e4, "Hz")
    """Sample rate (Hz)."""
    position_noise: float = ranged(5.0e-4, 0.0, 0.1, "m")
    """Standard deviation per axis (m)."""
    attitude_noise: float = ranged(0.2, 0.0, 10.0, "deg")
    """Standard deviation per axis of the attitude error (deg)."""
    latency: float = ranged(0.0, 0.0, 1.0, "s")
    """Delay of each sample (s)."""
    dropouts: list[list[float]] = dc.field(default_factory=list)
    """[start, end] windows (s) with no samples."""


@dc.dataclass
class FtConfig:
    """6-axis force/torque sensor at E and its signal chain."""

    rate: float = ranged(1000.0, 1.0, 1e5, "Hz")
    """Sample rate (Hz)."""
    force_noise: float = ranged(0.05, 0.0, 10.0, "N")
    """Standard deviation per axis (N)."""
    torque_noise: float = ranged(0.005, 0.0, 1.0, "N m")
    """Standard deviation per axis (N m)."""
    cutoff: float = ranged(10.0, 0.01, 1e4, "Hz")
    """Butterworth cut-off (Hz)."""
    order: int = 2
    """Butterworth order."""
    deadband: float = ranged(0.2, 0.0, 10.0, "N")
    """Deadband half-width per axis after the filter (N)."""
    torque_deadband: float = ranged(0.02, 0.0, 1.0, "N m")
    """Deadband half-width per axis of the measured torque after the filter (N m; four
    times the default ``torque_noise``, as the force's 0.2 N is four times its noise)."""
    tool_com: list[float] = ranged([-0.015, 0.0, 0.0], 0.0, 1.0, "m", magnitude=True)
    """Centre of mass of the tool tip beyond the sensor, from E, in E (m; the SDF's
    ``tool_tip`` inertial pose): the moment of its weight about E is removed from the
    measured torque."""
    latency: float = ranged(0.0, 0.0, 1.0, "s")
    """Time from a sample to its reading at the signal chain (s; a whole number of
    sample periods): the sensor's internal filtering and its bus.  0 by default: the
    paper gives none; a few ms is typical of a serial or EtherCAT FT sensor."""
    tool_mass: float = ranged(0.02, 0.0, 10.0, "kg")
    """Mass of the tool tip beyond the sensor (kg), whose weight the force path removes
    with the estimated attitude (a calibration value; the SDF's ``tool_tip`` link)."""
    deadband_mode: str = "hard"
    """``hard``: zero inside the band, the filtered value unchanged outside it, so a force
    above the threshold reaches the controller unbiased.  ``shifted``:
    ``sign(f) max(|f| - deadband, 0)``, continuous but 0.2 N short of every force above
    the threshold; the NMPC holds that bias over its horizon and, having no integral
    action, turns it into a steady position offset (measured: 46 mm against 1.2 mm with
    ``hard`` on the free-flight pulse).  The paper says only that "a deadband of 0.2 N is
    applied to the filtered measurements"."""


@dc.dataclass
class UkfConfig:
    """The Unscented Kalman Filter fusing IMU and motion capture.  It predicts at the IMU
    rate (``sensors.imu.rate``) and corrects at each motion-capture sample, so it has no
    rate of its own."""

    alpha: float = 1.0
    """Sigma-point spread (scaled unscented transform)."""
    beta: float = 2.0
    """Prior-distribution parameter of the unscented transform (2 is optimal for Gaussians)."""
    kappa: float = 0.0
    """Secondary sigma-point scaling (15 + kappa must be positive)."""
    initial_position_std: float = ranged(0.01, 1e-6, 10.0, "m")
    """Initial standard deviation of the position estimate."""
    initial_velocity_std: float = ranged(0.05, 1e-6, 10.0, "m/s")
    """Initial standard deviation of the velocity estimate."""
    initial_attitude_std: float = ranged(2.0, 1e-4, 180.0, "deg")
    """deg."""
    process_noise_scale: float = 1.0
    """Multiplies the IMU noise densities in the process noise."""
    imu_outage_accel_density: float = ranged(2.0, 0.0, 100.0, "m/s^2/sqrt(Hz)")
    """While the IMU sample is stale (non-finite samples: the last finite one is held),
    the process noise of the velocity grows by this density squared (m/s^2/sqrt(Hz)), so
    that the covariance covers what the held sample misses (2.0: 0.63 m/s after 0.1 s)
    and the motion-capture gate keeps accepting the samples that correct it."""
    imu_outage_gyro_density: float = ranged(0.5, 0.0, 100.0, "rad/s/sqrt(Hz)")
    """The same for the attitude (rad/s/sqrt(Hz); 0.5: 9 deg after 0.1 s)."""
    max_consecutive_rejections: int = 10
    """After this many motion-capture samples in a row rejected by the gate (10: 67 ms at
    150 Hz) the filter re-initializes its pose from the next sample: position and attitude
    set to it, the covariance back to its initial value with the velocity standard
    deviation raised to ``reset_velocity_std`` (counted in ``estimator_status.resets``).
    0 never re-initializes."""
    reset_velocity_std: float = ranged(0.5, 1e-6, 10.0, "m/s")
    """Velocity standard deviation (m/s) after a re-initialization."""
    degraded_after: float = ranged(0.1, 1e-4, 100.0, "s")
    """``estimator_status.degraded`` is 1 while the IMU sample is stale or the last fused
    motion-capture sample is older than this (s)."""

    def check(self) -> None:
        """Sigma-point parameters and the estimator's tuning."""
        if not 1e-4 <= self.alpha <= 10.0:
            raise ConfigError(f"sensors.ukf.alpha: must be in [1e-4, 10] (sigma-point spread; "
                              f"1e-3 to 1 is usual), got {self.alpha}", "sensors.ukf.alpha")
        if not 0.0 <= self.beta <= 100.0:
            raise ConfigError(f"sensors.ukf.beta: must be in [0, 100] (2 is optimal for "
                              f"Gaussians), got {self.beta}", "sensors.ukf.beta")
        if not -15.0 < self.kappa <= 1000.0:
            raise ConfigError(f"sensors.ukf.kappa: must be in (-15, 1000] (the error state has "
                              f"15 dimensions and 15 + kappa must be positive), got {self.kappa}",
                              "sensors.ukf.kappa")
        if not 0.0 < self.process_noise_scale <= 1000.0:
            raise ConfigError(f"sensors.ukf.process_noise_scale: must be in (0, 1000], got "
                              f"{self.process_noise_scale}", "sensors.ukf.process_noise_scale")
        for name in ("initial_position_std", "initial_velocity_std", "initial_attitude_std",
                     "reset_velocity_std", "degraded_after"):
            _positive(f"sensors.ukf.{name}", getattr(self, name))
        for name in ("imu_outage_accel_density", "imu_outage_gyro_density"):
            _at_least(f"sensors.ukf.{name}", getattr(self, name), 0.0)
        if not (isinstance(self.max_consecutive_rejections, int)
                and 0 <= self.max_consecutive_rejections <= 10**6):
            raise ConfigError(f"sensors.ukf.max_consecutive_rejections: must be an integer in "
                              f"[0, 1e6] (0: never re-initialize), got "
                              f"{self.max_consecutive_rejections!r}",
                              "sensors.ukf.max_consecutive_rejections")


@dc.dataclass
class SensorsConfig:
    """Sensor models and the estimator (used with ``estimation: ukf``).  Their noise
    comes from Drake ``RandomSource`` blocks seeded by ``Scenario.random_seed``."""
    imu: ImuConfig = dc.field(default_factory=ImuConfig)
    mocap: MocapConfig = dc.field(default_factory=MocapConfig)
    ft: FtConfig = dc.field(default_factory=FtConfig)
    ukf: UkfConfig = dc.field(default_factory=UkfConfig)

    def check(self) -> None:
        """The IMU, motion-capture and FT rules (the UKF's are in :class:`UkfConfig`)."""
        _length("sensors.ft.tool_com", self.ft.tool_com, 3)
        for name in ("imu.rate", "imu.gyro_noise_density", "imu.accel_noise_density",
                     "mocap.rate", "ft.rate", "ft.cutoff"):
            group, field = name.split(".")
            _positive(f"sensors.{name}", getattr(getattr(self, group), field))
        for name in ("imu.gyro_bias_random_walk", "imu.accel_bias_random_walk",
                     "imu.gyro_bias_initial", "imu.accel_bias_initial", "mocap.position_noise",
                     "mocap.attitude_noise", "mocap.latency", "ft.force_noise", "ft.torque_noise",
                     "ft.deadband", "ft.latency"):
            group, field = name.split(".")
            v = getattr(getattr(self, group), field)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"sensors.{name}: must be finite and >= 0, got {v}",
                                  f"sensors.{name}")
        if self.ft.latency > 1.0:
            raise ConfigError(f"sensors.ft.latency: must be at most 1 s, got {self.ft.latency}",
                              "sensors.ft.latency")
        ft_steps = self.ft.latency * self.ft.rate
        if abs(ft_steps - round(ft_steps)) > 1e-6:
            raise ConfigError(f"sensors.ft.latency: must be a whole number of sample periods "
                              f"(1 / sensors.ft.rate = {1.0 / self.ft.rate:g} s), got "
                              f"{self.ft.latency:g} s", "sensors.ft.latency")
        if self.ft.cutoff >= 0.5 * self.ft.rate:
            raise ConfigError(f"sensors.ft.cutoff: must be below the Nyquist frequency "
                              f"sensors.ft.rate / 2 = {0.5 * self.ft.rate:g} Hz, got {self.ft.cutoff}",
                              "sensors.ft.cutoff")
        if self.ft.deadband_mode not in ("hard", "shifted"):
            raise ConfigError(f"sensors.ft.deadband_mode: must be hard or shifted, got "
                              f"{self.ft.deadband_mode!r}", "sensors.ft.deadband_mode")
        if not 1 <= self.ft.order <= MAX_FILTER_ORDER:
            raise ConfigError(f"sensors.ft.order: must be in [1, {MAX_FILTER_ORDER}] (see "
                              f"apc_drake.config.MAX_FILTER_ORDER), got {self.ft.order}",
                              "sensors.ft.order")
        for i, w in enumerate(self.mocap.dropouts):
            if len(w) != 2 or not 0.0 <= w[0] < w[1]:
                raise ConfigError(f"sensors.mocap.dropouts[{i}]: needs [start, end] with "
                                  f"0 <= start < end, got {w!r}", "sensors.mocap.dropouts")
        for i, w in enumerate(self.imu.faults):
            if len(w) != 2 or not 0.0 <= w[0] < w[1]:
                raise ConfigError(f"sensors.imu.faults[{i}]: needs [start, end] with "
                                  f"0 <= start < end, got {w!r}", f"sensors.imu.faults[{i}]")
        if not (np.isfinite(self.ft.tool_mass) and self.ft.tool_mass >= 0):
            raise ConfigError(f"sensors.ft.tool_mass: must be finite and >= 0, got {self.ft.tool_mass}",
                              "sensors.ft.tool_mass")


@dc.dataclass
class SimulationConfig:
    """Simulation set-up."""

    duration: float = 5.0
    """Simulated time (s)."""
    plant: MultibodyPlantConfig = dc.field(default_factory=lambda: MultibodyPlantConfig(
        time_step=0.001, discrete_contact_approximation="sap", contact_model="point"))
    """Drake's MultibodyPlantConfig (time step, contact model, discrete solver)."""
    initial_position: list[float] = dc.field(default_factory=lambda: [0.0, 0.0, 1.0])
    """Initial body-origin position in W (m)."""
    initial_yaw_deg: float = 0.0
    """Initial yaw of the body (deg, about z_W)."""
    publish_period: float = 0.01
    """Logging period (s)."""
    control_delay: float = 0.0
    """Time from a controller update to the rotors acting on its command (s, a whole
    number of plant steps; the control-path latency).  0: the command acts from the
    instant it is computed, as the NMPC's prediction assumes.  The paper's solver takes
    about 2.2 ms per step."""
    rotor_time_constant: float = 0.0
    """First-order lag (s) of each rotor's physical thrust behind its commanded thrust
    (motor + ESC): ``tau d(gamma_real)/dt = gamma - gamma_real``, exact discretization at
    the plant step.  0: the thrust is the commanded thrust, as the NMPC's model assumes.
    Motor + ESC time constants of multirotors of this size are about 20-60 ms."""
    robot_model: str = "package://apc_drake/hexarotor.sdf"
    """SDFormat model of the hexarotor (links ``body`` and ``tool_tip``, fixed joint
    ``ft_sensor``); ``package://apc_drake/`` is this package's ``models/`` folder."""

    def check(self) -> None:
        """Run length, plant step, contact model, delays."""
        _positive("simulation.duration", self.duration)
        _positive("simulation.plant.time_step", self.plant.time_step)
        _positive("simulation.publish_period", self.publish_period)
        _length("simulation.initial_position", self.initial_position, 3)
        _one_of("simulation.plant.discrete_contact_approximation",
                self.plant.discrete_contact_approximation, ("sap", "tamsi", "similar", "lagged"))
        _positive("simulation.plant.penetration_allowance", self.plant.penetration_allowance)
        _positive("simulation.plant.stiction_tolerance", self.plant.stiction_tolerance)
        _at_least("simulation.plant.sap_near_rigid_threshold", self.plant.sap_near_rigid_threshold,
                  0.0)
        _one_of("simulation.plant.contact_surface_representation",
                self.plant.contact_surface_representation, ("triangle", "polygon"))
        if self.plant.contact_model not in CONTACT_MODELS:
            raise ConfigError(f"simulation.plant.contact_model: one of {list(CONTACT_MODELS)}"
                              " (strict 'hydroelastic' has no fallback for the airframe's "
                              f"box), got {self.plant.contact_model!r}",
                              "simulation.plant.contact_model")
        if not 0.0 <= self.rotor_time_constant <= 1.0:
            raise ConfigError(f"simulation.rotor_time_constant: must be in [0, 1] s, got "
                              f"{self.rotor_time_constant}", "simulation.rotor_time_constant")
        if not (np.isfinite(self.control_delay) and self.control_delay >= 0):
            raise ConfigError(f"simulation.control_delay: must be finite and >= 0, got "
                              f"{self.control_delay}", "simulation.control_delay")
        if self.plant.time_step > 0:
            steps = self.control_delay / self.plant.time_step
            if abs(steps - round(steps)) > 1e-9:
                raise ConfigError("simulation.control_delay: must be a whole number of plant "
                                  f"steps (simulation.plant.time_step = {self.plant.time_step:g} s), "
                                  f"got {self.control_delay:g} s",
                                  "simulation.control_delay")
        if not isinstance(self.robot_model, str) or not self.robot_model.strip():
            raise ConfigError(f"simulation.robot_model: must name an SDFormat file, got "
                              f"{self.robot_model!r}", "simulation.robot_model")


@dc.dataclass
class MismatchConfig:
    """How the simulated robot differs from the model the controllers use (the
    ``robot`` section, which stays nominal).  Applied to the plant only: its Context
    parameters (mass, inertia, centre of mass, the tool's frame) and the propellers'
    thrust ratio.  The defaults are no mismatch."""

    mass_scale: float = ranged(1.0, 0.2, 5.0, "-")
    """The body link's mass times this."""
    inertia_scale: float = ranged(1.0, 0.2, 5.0, "-")
    """The body's central rotational inertia times this (one factor for all axes: this
    robot is nearly flat, Iz = Ix + Iy, so scaling the axes independently would break
    the triangle inequality that any rigid body satisfies)."""
    com_offset: list[float] = dc.field(default_factory=lambda: [0.0, 0.0, 0.0])
    """The body's centre of mass moved by this (m, in B)."""
    tool_offset: list[float] = dc.field(default_factory=lambda: [0.0, 0.0, 0.0])
    """The tool tip (the force/torque sensor frame) moved by this (m, in B): a tool
    longer or shorter than the controllers believe."""
    thrust_scale: float = ranged(1.0, 0.2, 5.0, "-")
    """Every rotor's thrust (and drag moment) times this: a thrust coefficient off by
    ``thrust_scale - 1``."""

    def check(self) -> None:
        """Offsets of three numbers and bounded length (the scales' ranges are stated
        with them)."""
        for name in ("com_offset", "tool_offset"):
            _length(f"mismatch.{name}", getattr(self, name), 3)
        if not float(np.linalg.norm(self.com_offset)) <= 0.1:
            raise ConfigError(f"mismatch.com_offset: must be at most 0.1 m long, got "
                              f"{self.com_offset}", "mismatch.com_offset")
        if not float(np.linalg.norm(self.tool_offset)) <= 0.2:
            raise ConfigError(f"mismatch.tool_offset: must be at most 0.2 m long, got "
                              f"{self.tool_offset}", "mismatch.tool_offset")


CONTACT_MODELS = ("point", "hydroelastic_with_fallback")
"""The plant contact models a scenario may use: point contact (the default), or the tool
tip as a compliant hydroelastic sphere against the rigid hydroelastic wall
(``models/hexarotor.sdf``), with point contact for the rest."""

DistributionVariant = typing.Union[float, schema.Deterministic, schema.Gaussian, schema.Uniform,
                                   schema.UniformDiscrete]
"""Drake's ``schema::DistributionVariant``: a plain number (deterministic) or one of the
tagged scalar distributions ``!Deterministic {value: v}``, ``!Gaussian {mean: m, stddev:
s}``, ``!Uniform {min: a, max: b}``, ``!UniformDiscrete {values: [...]}``;
``schema.ToDistribution`` turns it into a distribution with ``.Sample(generator)``."""

DistributionVector3Variant = typing.Union[np.ndarray, schema.DeterministicVector[3],
                                          schema.GaussianVector[3], schema.UniformVector[3]]
"""Drake's ``schema::DistributionVectorVariant<3>`` (the type of
``schema.Transform.translation``) without the scalar alternatives, which Drake refuses for
a fixed size of 3: a list of 3 numbers or ``!DeterministicVector {value: [...]}``,
``!GaussianVector {mean: [...], stddev: [...]}`` (one ``stddev`` for all elements, or
three), ``!UniformVector {min: [...], max: [...]}``; ``schema.ToDistributionVector``."""


@dc.dataclass
class MismatchUncertainty:
    """Distributions of the ``mismatch`` fields (each draws the field's value itself; unset:
    the scenario's value)."""

    mass_scale: typing.Optional[DistributionVariant] = None
    """``mismatch.mass_scale``: the body link's mass factor, e.g. ``!Uniform {min: 0.9,
    max: 1.1}`` for +-10 %."""
    inertia_scale: typing.Optional[DistributionVariant] = None
    """``mismatch.inertia_scale``: the body's rotational inertia factor."""
    com_offset: typing.Optional[DistributionVector3Variant] = None
    """``mismatch.com_offset``: the centre-of-mass offset (m, in B), e.g. ``!GaussianVector
    {mean: [0, 0, 0], stddev: [0.01]}``."""
    tool_offset: typing.Optional[DistributionVector3Variant] = None
    """``mismatch.tool_offset``: the tool tip's offset (m, in B)."""
    thrust_scale: typing.Optional[DistributionVariant] = None
    """``mismatch.thrust_scale``: every rotor's thrust factor."""


@dc.dataclass
class SensorUncertainty:
    """Distributions of one sensor's fields (``sensors.mocap`` or ``sensors.ft``)."""

    latency: typing.Optional[DistributionVariant] = None
    """The sensor's ``latency`` (s).  ``sensors.ft.latency`` is a whole number of sample
    periods, so give it as ``!UniformDiscrete {values: [...]}``."""


@dc.dataclass
class SensorsUncertainty:
    """Distributions of ``sensors`` fields."""

    mocap: SensorUncertainty = dc.field(default_factory=SensorUncertainty)
    ft: SensorUncertainty = dc.field(default_factory=SensorUncertainty)


@dc.dataclass
class SimulationUncertainty:
    """Distributions of ``simulation`` fields."""

    control_delay: typing.Optional[DistributionVariant] = None
    """``simulation.control_delay`` (s; a whole number of plant steps, so
    ``!UniformDiscrete {values: [...]}``)."""
    rotor_time_constant: typing.Optional[DistributionVariant] = None
    """``simulation.rotor_time_constant`` (s)."""


@dc.dataclass
class WallUncertainty:
    """Distributions of ``wall`` fields."""

    face_x: typing.Optional[DistributionVariant] = None
    """``wall.face_x`` (m)."""
    tip_stiffness: typing.Optional[DistributionVariant] = None
    """``wall.tip_stiffness`` (N/m)."""
    tip_relaxation_time: typing.Optional[DistributionVariant] = None
    """``wall.tip_relaxation_time`` (s)."""


@dc.dataclass
class ExternalForceUncertainty:
    """Distributions of ``external_force`` fields."""

    force: typing.Optional[DistributionVector3Variant] = None
    """``external_force.force`` (N, in W)."""


@dc.dataclass
class UncertaintyConfig:
    """The distributions of a Monte Carlo study (``apc montecarlo``; ignored by ``apc
    run``), Drake's typed distributions written with their YAML tags.  The section mirrors
    the plant-side sections it may randomize (only those, so that the controllers and the
    estimator keep their nominal models): ``uncertainty.mismatch.mass_scale`` draws
    ``mismatch.mass_scale``, and so on.  Each distribution draws the field's value itself
    (not an offset from the scenario's value); an unset field keeps the scenario's value.
    Sample ``k`` draws the set fields in this schema's order from one
    ``RandomGenerator`` (:func:`apc_drake.studies.montecarlo.draw_sample`).

    A field with a physical range (``docs/scenario_fields.md``) must have a distribution
    whose every draw is inside it: a ``!Uniform`` or ``!UniformDiscrete`` reaching outside
    the range, or a ``!Gaussian`` (unbounded) on a ranged field, is refused when the
    scenario is loaded (nothing is clipped or drawn again).  The other rules of a field
    (e.g. ``mismatch.com_offset`` at most 0.1 m long, a latency a whole number of sample
    periods) are checked on every drawn sample before any run starts; a sample that breaks
    one stops the study with an error naming the sample and the field.  Empty: every sample
    is nominal."""

    mismatch: MismatchUncertainty = dc.field(default_factory=MismatchUncertainty)
    sensors: SensorsUncertainty = dc.field(default_factory=SensorsUncertainty)
    simulation: SimulationUncertainty = dc.field(default_factory=SimulationUncertainty)
    wall: WallUncertainty = dc.field(default_factory=WallUncertainty)
    external_force: ExternalForceUncertainty = dc.field(
        default_factory=ExternalForceUncertainty)

    def check(self) -> None:
        """Each distribution proper (min <= max, stddev >= 0, values given, 3 elements
        for a vector field) and, where the field has a physical range, inside it."""
        for field, dist in uncertain_fields(self):
            _check_distribution(f"uncertainty.{field}", field, dist)


def _uncertain_paths(cls=UncertaintyConfig, path: str = "") -> list[tuple[str, bool]]:
    """(dotted scenario path, whether it is a 3-vector) of every field the ``uncertainty``
    schema may draw, in its order."""
    out = []
    hints = typing.get_type_hints(cls)
    for f in dc.fields(cls):
        where = f"{path}.{f.name}" if path else f.name
        tp = hints[f.name]
        if dc.is_dataclass(tp):
            out += _uncertain_paths(tp, where)
        else:
            out.append((where, schema.UniformVector[3] in typing.get_args(tp)))
    return out


UNCERTAIN_FIELDS = tuple(p for p, _ in _uncertain_paths())
"""The scenario fields the ``uncertainty`` section may draw (the plant side only)."""
_VECTOR_FIELDS = frozenset(p for p, vec in _uncertain_paths() if vec)


def uncertain_fields(u: UncertaintyConfig) -> list[tuple[str, object]]:
    """``(scenario field path, distribution)`` for every field ``u`` draws (those set), in
    the order they are drawn."""
    out = []
    for field in UNCERTAIN_FIELDS:
        obj = u
        for part in field.split("."):
            obj = getattr(obj, part)
        if obj is not None:
            out.append((field, obj))
    return out


def is_vector_field(field: str) -> bool:
    """Whether uncertain scenario field ``field`` is a 3-vector (drawn with
    ``schema.ToDistributionVector``) rather than a number (``schema.ToDistribution``)."""
    return field in _VECTOR_FIELDS


def _target_field(field: str) -> dc.Field:
    """The scenario dataclass field at dotted path ``field``."""
    cls = Scenario
    *head, last = field.split(".")
    for part in head:
        cls = typing.get_type_hints(cls)[part]
    return next(f for f in dc.fields(cls) if f.name == last)


def _intervals(dist) -> list[tuple[float, float] | None]:
    """The interval every draw of each element lies in (one per point of a discrete
    distribution); ``None`` for an unbounded element (a Gaussian with stddev > 0)."""
    if isinstance(dist, (int, float)):
        return [(float(dist), float(dist))]
    if isinstance(dist, np.ndarray):
        return [(float(v), float(v)) for v in dist]
    name = type(dist).__name__
    if isinstance(dist, schema.Deterministic):
        return [(dist.value, dist.value)]
    if isinstance(dist, schema.Gaussian):
        return [(dist.mean, dist.mean) if dist.stddev == 0 else None]
    if isinstance(dist, schema.Uniform):
        return [(dist.min, dist.max)]
    if isinstance(dist, schema.UniformDiscrete):
        return [(float(v), float(v)) for v in dist.values]
    if name.startswith("DeterministicVector"):
        return [(float(v), float(v)) for v in dist.value]
    if name.startswith("UniformVector"):
        return [(float(a), float(b)) for a, b in zip(dist.min, dist.max)]
    if name.startswith("GaussianVector"):
        std = list(dist.stddev) * (len(dist.mean) if len(dist.stddev) == 1 else 1)
        return [(float(m), float(m)) if s == 0 else None for m, s in zip(dist.mean, std)]
    raise TypeError(f"not a Drake distribution: {dist!r}")


def _check_distribution(path: str, field: str, dist) -> None:
    """One distribution of the ``uncertainty`` section (``path``) for scenario ``field``."""
    name = type(dist).__name__.split("𝓣")[0]
    if isinstance(dist, (schema.Uniform,)) and not dist.min <= dist.max:
        raise ConfigError(f"{path}: !Uniform needs min <= max, got min {dist.min:g}, max "
                          f"{dist.max:g}", path)
    if name == "UniformVector" and not np.all(np.asarray(dist.min) <= np.asarray(dist.max)):
        raise ConfigError(f"{path}: !UniformVector needs min <= max in every element, got "
                          f"min {list(dist.min)}, max {list(dist.max)}", path)
    if isinstance(dist, schema.Gaussian) and not dist.stddev >= 0:
        raise ConfigError(f"{path}: !Gaussian needs stddev >= 0, got {dist.stddev:g}", path)
    if name == "GaussianVector":
        if len(dist.stddev) not in (1, 3) or not np.all(np.asarray(dist.stddev) >= 0):
            raise ConfigError(f"{path}: !GaussianVector needs stddev of 1 or 3 elements, "
                              f"each >= 0, got {list(dist.stddev)}", path)
    if isinstance(dist, schema.UniformDiscrete) and not dist.values:
        raise ConfigError(f"{path}: !UniformDiscrete needs at least one value", path)
    if isinstance(dist, np.ndarray) and len(dist) != 3:
        raise ConfigError(f"{path}: needs 3 entries, got {len(dist)}", path)
    meta = _target_field(field).metadata
    if "range" not in meta:
        return                   # the field's other rules: checked on every drawn sample
    low, high = meta["range"]
    for interval in _intervals(dist):
        if interval is None:
            raise ConfigError(f"{path}: {field} has a physical range [{low:g}, {high:g}] "
                              f"{meta['unit']} and a !{name} draws outside any range; use "
                              "a bounded distribution (!Uniform, !UniformDiscrete)", path)
        a, b = interval
        if meta["zero_unused"] and a == b == 0:
            continue
        lo, hi = a, b
        if meta["magnitude"]:
            lo, hi = (0.0 if a <= 0 <= b else min(abs(a), abs(b))), max(abs(a), abs(b))
        if not (low <= lo and hi <= high):
            what = "|value|" if meta["magnitude"] else "value"
            raise ConfigError(f"{path}: draws {what}s in [{lo:g}, {hi:g}], outside the "
                              f"physical range of {field}, [{low:g}, {high:g}] "
                              f"{meta['unit']}", path)


def describe_distribution(dist) -> str:
    """A distribution as its YAML text, e.g. ``!Uniform {min: 0.9, max: 1.1}``."""
    if isinstance(dist, (int, float)):
        return f"{float(dist):g}"
    if isinstance(dist, np.ndarray):
        return "[" + ", ".join(f"{v:g}" for v in dist) + "]"
    name = type(dist).__name__.split("𝓣")[0]

    def text(v):
        if isinstance(v, (list, np.ndarray)):
            return "[" + ", ".join(f"{float(x):g}" for x in v) + "]"
        return f"{float(v):g}"

    fields = ", ".join(f"{f.name}: {text(getattr(dist, f.name))}" for f in type(dist).__fields__)
    return f"!{name} {{{fields}}}"


@dc.dataclass
class Scenario:
    """One experiment: which controller, robot, impedance, NMPC, world and run length."""

    name: str = "hover"
    """The scenario's name: a plain file name, used for results folders and titles."""
    controller: str = "none"
    """"pac", "sota" or "none" (rotors held at the hover thrusts)."""
    robot: RobotConfig = dc.field(default_factory=RobotConfig)
    impedance: ImpedanceConfig = dc.field(default_factory=ImpedanceConfig)
    nmpc: NmpcConfig = dc.field(default_factory=NmpcConfig)
    reference: ReferenceConfig = dc.field(default_factory=ReferenceConfig)
    external_force: ExternalForceConfig = dc.field(default_factory=ExternalForceConfig)
    wall: WallConfig = dc.field(default_factory=WallConfig)
    surface_estimator: SurfaceEstimatorConfig = dc.field(
        default_factory=SurfaceEstimatorConfig)
    """The online contact-surface estimate (logged; see :class:`SurfaceEstimatorConfig`)."""
    estimation: str = "perfect"
    """Which estimate the controller reads: ``perfect``, the plant's true state and the
    true tool force; ``ukf``, the Unscented Kalman Filter's estimate (IMU + motion
    capture) and the force path's reading of the FT sensor (the paper's set-up)."""
    sensors: SensorsConfig = dc.field(default_factory=SensorsConfig)
    simulation: SimulationConfig = dc.field(default_factory=SimulationConfig)
    mismatch: MismatchConfig = dc.field(default_factory=MismatchConfig)
    """The simulated robot's deviation from the ``robot`` section (plant side only)."""
    uncertainty: UncertaintyConfig = dc.field(default_factory=UncertaintyConfig)
    """Distributions for ``apc montecarlo`` (ignored by ``apc run``)."""
    random_seed: int = 1
    """Seed of the Context's random state (sensor noise, initial IMU biases): ``run()``
    calls ``diagram.SetRandomContext(context, RandomGenerator(random_seed))``."""
    simulator: SimulatorConfig = dc.field(default_factory=SimulatorConfig)
    """Drake's SimulatorConfig, applied with ``ApplySimulatorConfig`` (the loop is
    discrete; ``target_realtime_rate`` matters: 0 runs as fast as possible, and the live
    view (``apc run --meshcat``) uses 1 unless set)."""
    visualization: VisualizationConfig = dc.field(
        default_factory=lambda: VisualizationConfig(publish_period=1.0 / 30.0))
    """Drake's VisualizationConfig, applied with ``ApplyVisualizationConfig`` when a
    Meshcat is given (live view or recording)."""

    def check(self) -> None:
        """The top-level fields and the rules between sections (the Drake structs,
        which have no ``check`` of their own, are checked here too)."""
        s = self
        if not (isinstance(s.name, str) and NAME_PATTERN.match(s.name)):
            raise ConfigError(f"name: must be a plain file name (letters, digits, '_', '-', "
                              f"'.', '+', at most 100, not starting with '.'), got {s.name!r}",
                              "name")
        if s.controller not in CONTROLLERS:
            raise ConfigError(f"controller: must be one of {CONTROLLERS}, got "
                              f"{s.controller!r}", "controller")
        if s.estimation not in ESTIMATION:
            raise ConfigError(f"estimation: must be one of {', '.join(ESTIMATION)} (the "
                              f"estimator's name), got {s.estimation!r}", "estimation")
        if not (isinstance(s.random_seed, int) and 0 <= s.random_seed < 2**32):
            raise ConfigError(f"random_seed: must be an integer in [0, 2^32), got "
                              f"{s.random_seed!r}", "random_seed")
        n, sim, se = s.nmpc, s.simulation, s.sensors
        ctrl_steps = 1.0 / (n.rate * sim.plant.time_step)
        if abs(ctrl_steps - round(ctrl_steps)) > 1e-9:
            raise ConfigError("simulation.plant.time_step: the control period 1/nmpc.rate must "
                              f"be a whole number of plant steps, got {1.0 / n.rate:g} s / "
                              f"{sim.plant.time_step:g} s", "simulation.plant.time_step")
        sc = s.simulator
        _one_of("simulator.integration_scheme", sc.integration_scheme, GetIntegrationSchemes())
        _positive("simulator.max_step_size", sc.max_step_size)
        _positive("simulator.accuracy", sc.accuracy)
        _at_least("simulator.target_realtime_rate", sc.target_realtime_rate, 0.0)
        if sc.start_time != 0.0:
            raise ConfigError(f"simulator.start_time: runs start at 0 s (the scenario's times "
                              f"count from there), got {sc.start_time}", "simulator.start_time")
        _positive("visualization.publish_period", s.visualization.publish_period)
        if s.impedance.rotational.enabled and n.force_model != "constant":
            raise ConfigError(f"nmpc.force_model: the rotational impedance's prediction "
                              f"holds the measured force and torque (constant); got "
                              f"{n.force_model!r} with impedance.rotational.enabled",
                              "nmpc.force_model")
        if uses_estimation(s):
            plant_rate = 1.0 / sim.plant.time_step
            for name in ("imu.rate", "mocap.rate", "ft.rate"):
                group, field = name.split(".")
                rate = getattr(getattr(se, group), field)
                if rate > plant_rate * (1 + 1e-9):
                    raise ConfigError(f"sensors.{name}: {rate:g} Hz is above the plant rate "
                                      f"{plant_rate:g} Hz (1 / simulation.plant.time_step): "
                                      "the sensors sample the plant, which changes once per "
                                      "step", f"sensors.{name}")


FEEDBACK_CONTROLLERS = ("pac", "sota")
"""The controller blocks (:data:`apc_drake.control.blocks.CONTROLLER_FACTORIES`): what a
study compares, in this order."""
CONTROLLERS = ("none",) + FEEDBACK_CONTROLLERS
"""What ``controller`` may be: a controller block, or ``none`` (rotors held at hover)."""
ESTIMATION = ("perfect", "ukf")
"""What ``estimation`` may name: the true state, or the UKF."""
FORCE_MODELS = ("constant", "decaying", "environment")
"""The values of ``nmpc.force_model`` (:data:`apc_drake.nmpc.models.force.FORCE_MODELS`)."""


def uses_estimation(s: "Scenario") -> bool:
    """Whether the controller reads the estimator and the sensor chain (``estimation: ukf``)."""
    return s.estimation == "ukf"


def wall_normal(wall: "WallConfig") -> np.ndarray:
    """The unit normal of the wall's face pointing into the wall, in W."""
    a = math.radians(wall.tilt_deg)
    return np.array([math.cos(a), 0.0, -math.sin(a)])


def wall_face_x(wall: "WallConfig", z: float) -> float:
    """The x of the wall's face at height ``z``."""
    return wall.face_x + (z - wall.tilt_height) * math.tan(math.radians(wall.tilt_deg))


def _positive(path: str, value) -> None:
    values = np.atleast_1d(np.asarray(value, dtype=float))
    if values.size == 0 or not np.all(np.isfinite(values)) or np.any(values <= 0):
        raise ConfigError(f"{path}: must be finite and > 0, got {value!r}", path)


def _length(path: str, value, n: int) -> None:
    if len(value) != n:
        raise ConfigError(f"{path}: needs {n} entries, got {len(value)}", path)


NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]{0,99}$")
"""A scenario name is a plain file name (it names the results folder)."""
MAX_FILTER_ORDER = 8
"""Highest Butterworth order: the discrete state-space filter of a higher order at 10 Hz
on a 1 kHz sample rate has poles within 1e-3 of the unit circle and loses accuracy."""
MAX_INTERVALS = 200
"""Largest NMPC horizon in shooting intervals (the dense condensed QP has 6 N
variables and its factorization costs O(N^3))."""
MAX_EVENTS = 1.0e8
"""Most discrete events a run may schedule (sensor, plant, controller and logger ticks
over the duration): about an hour of simulation at the measured event costs."""
MAX_MEMORY = 4 * 2**30
"""Most memory (bytes) a run's logs, delay lines and QP workspaces may need."""


PULSE_RESOLUTION = 1e-6
"""Shortest external-force pulse, and earliest non-zero start (s): far below the plant
step, far above the spacing Drake's trajectories need between breakpoints."""

MAX_MAGNITUDE = 1e12
"""No number in a scenario is larger than this in magnitude (a bound far above any
physical value, and far enough below overflow that squares and products of a few
fields stay finite)."""


def _finite_everywhere(obj, path: str = "") -> None:
    """Every number anywhere in the scenario tree (dataclasses, lists, Drake configs)
    is finite and at most :data:`MAX_MAGNITUDE` in magnitude."""
    if isinstance(obj, bool):
        return
    if isinstance(obj, (float, int)):
        if not math.isfinite(obj):
            raise ConfigError(f"{path}: must be finite, got {obj}", path)
        if abs(obj) > MAX_MAGNITUDE and path != "random_seed":
            raise ConfigError(f"{path}: must be at most {MAX_MAGNITUDE:g} in magnitude, "
                              f"got {obj:g}", path)
        return
    if isinstance(obj, (list, tuple, np.ndarray)):
        for i, item in enumerate(obj):
            _finite_everywhere(item, f"{path}[{i}]")
        return
    if dc.is_dataclass(obj):
        names = [f.name for f in dc.fields(obj)]
    elif hasattr(type(obj), "__fields__"):
        names = [f.name for f in type(obj).__fields__]
    else:
        return
    for name in names:
        _finite_everywhere(getattr(obj, name), f"{path}.{name}" if path else name)


def _at_least(path: str, value, low, kind: str = "") -> None:
    if not value >= low:
        raise ConfigError(f"{path}: must be >= {low}{kind}, got {value!r}", path)


def _one_of(path: str, value, options) -> None:
    if value not in options:
        raise ConfigError(f"{path}: must be one of {', '.join(map(str, options))}, got "
                          f"{value!r}", path)


def estimated_cost(s: "Scenario") -> dict:
    """Rough size of a run, for the resource limits: ``events`` (discrete ticks over the
    duration), ``memory`` (bytes of logs, delay lines, QP workspaces) and its parts."""
    sim, se, n = s.simulation, s.sensors, s.nmpc
    T = sim.duration
    rates = {"simulation.plant.time_step": 1.0 / sim.plant.time_step,
             "nmpc.rate": n.rate if s.controller != "none" else 0.0,
             "simulation.publish_period": 1.0 / sim.publish_period}
    if uses_estimation(s):
        rates.update({"sensors.imu.rate": se.imu.rate, "sensors.mocap.rate": se.mocap.rate,
                      "sensors.ft.rate": se.ft.rate})
    N = int(n.num_intervals)
    nU = 6 * N
    qp = 8.0 * 8 * ((N + 1) * 18 + nU) * nU if s.controller != "none" else 0.0
    logged_width = 13 + 6 + 3 + 19 * (N + 1) + 9 + (6 + 6 + 5 if s.controller != "none" else 0)
    if uses_estimation(s):
        logged_width += 13 + 16 + 225 + 1 + 4 + 13 + 6 + 3
    logs = 8.0 * T * (logged_width / sim.publish_period
                      + ((N + 1) * 28 / 0.1 if s.controller != "none" else 0.0))
    delays = 8.0 * 9 * sim.control_delay / max(sim.plant.time_step, 1e-12)
    if uses_estimation(s):
        delays += 8.0 * 9 * se.mocap.latency / 1e-3 + 8.0 * 6 * se.ft.latency * se.ft.rate
    return {"events": T * sum(rates.values()), "rates": rates,
            "memory": qp + logs + delays, "qp": qp, "logs": logs, "delays": delays}


def _resource_limits(s: "Scenario") -> None:
    n, sim = s.nmpc, s.simulation
    if n.num_intervals > MAX_INTERVALS:
        raise ConfigError(f"nmpc.num_intervals: at most {MAX_INTERVALS} (a {6 * n.num_intervals}"
                          f"-variable dense QP every control step), got {n.num_intervals}",
                          "nmpc.num_intervals")
    cost = estimated_cost(s)
    if cost["events"] > MAX_EVENTS:
        worst = max(cost["rates"], key=cost["rates"].get)
        raise ConfigError(
            f"simulation.duration: {sim.duration:g} s would schedule {cost['events']:.3g} "
            f"discrete events (the fastest block: {worst} at {cost['rates'][worst]:.4g} Hz); "
            f"the limit is {MAX_EVENTS:.0e}, about an hour of computing (shorten the "
            "duration or lower the rates)", "simulation.duration")
    if cost["memory"] > MAX_MEMORY:
        part = max(("qp", "logs", "delays"), key=cost.get)
        field = {"qp": "nmpc.num_intervals", "logs": "simulation.publish_period",
                 "delays": "sensors.mocap.latency" if uses_estimation(s) and
                 s.sensors.mocap.latency > sim.control_delay else "simulation.control_delay"}[part]
        raise ConfigError(f"{field}: the run would need about {cost['memory'] / 2**30:.3g} GiB "
                          f"({part}: {cost[part] / 2**30:.3g} GiB); the limit is "
                          f"{MAX_MEMORY / 2**30:g} GiB", field)


def check_sections(obj) -> None:
    """Run the rules of every section of the config tree ``obj``: each section's own
    ``check()`` (its rules stand beside its fields), its subsections' first."""
    if not dc.is_dataclass(obj):
        return
    for f in dc.fields(obj):
        value = getattr(obj, f.name)
        if dc.is_dataclass(value):
            check_sections(value)
        elif isinstance(value, list):
            for item in value:
                check_sections(item)
    if hasattr(obj, "check"):
        obj.check()


def validate(s: Scenario) -> Scenario:
    """Check every rule on the scenario; raise :class:`ConfigError` naming the field.

    The rules are where their fields are: every number finite and bounded
    (:func:`_finite_everywhere`), each field's physical range (:func:`ranged`, read by
    :func:`check_ranges`), each section's ``check()`` (:func:`check_sections`), the rules
    between sections (:meth:`Scenario.check`), then the size of the run
    (:func:`_resource_limits`).  Returns the scenario so calls can be chained.
    """
    _finite_everywhere(s)
    check_ranges(s)
    check_sections(s)
    _resource_limits(s)
    return s


def scenario_warnings(s: Scenario) -> list[str]:
    """What a valid scenario asks for that its run will not reach: time windows (the
    external-force pulse, sensor faults and dropouts, waypoints) that begin after the
    end of the run (a run shortened with ``--set``, usually).  Printed by ``apc run`` and
    kept in ``metrics.json``."""
    end = s.simulation.duration
    out = []
    ef = s.external_force
    if ef.enabled and ef.start >= end:
        out.append(f"external_force: the pulse starts at {ef.start:g} s, after the end of "
                   f"the run ({end:g} s): no force is applied")
    for label, windows in (("sensors.imu.faults", s.sensors.imu.faults),
                           ("sensors.mocap.dropouts", s.sensors.mocap.dropouts)):
        late = [i for i, w in enumerate(windows) if len(w) == 2 and w[0] >= end]
        if late and uses_estimation(s):
            out.append(f"{label}: window(s) {late} start after the end of the run "
                       f"({end:g} s)")
    late = [i for i, wp in enumerate(s.reference.waypoints) if wp and wp[0] > end]
    if late:
        out.append(f"reference.waypoints: {len(late)} waypoint(s) after the end of the run "
                   f"({end:g} s) are not reached")
    return out


def load_scenario(path: str | Path | None = None, overrides: list[str] | None = None,
                  data: str | None = None, checks=None) -> Scenario:
    """Load a scenario from a YAML file (or a YAML string), apply overrides, validate.

    Each override is a YAML snippet merged on top, e.g. ``"controller: sota"`` or
    ``"{impedance: {damping_ratio: 0.5}}"``.  Every problem raises :class:`ConfigError`
    naming the field and where the value came from (file and line, or the ``--set``
    snippet): YAML syntax, duplicate or unknown keys, wrong types
    (:mod:`apc_drake.yamlcheck`), then the rules of :func:`validate`, then ``checks``
    (a function of the validated scenario that raises :class:`ConfigError`, such as
    :func:`apc_drake.scenarios.run.check_scenario`, whose build-time checks then name
    their sources too).
    """
    sources = []
    if path is not None:
        try:
            sources.append(yamlcheck.file_source(path))
        except yamlcheck.YamlFieldError as exc:
            raise ConfigError(f"scenario {path}: {exc.problem}", "") from None
    if data is not None:
        sources.append(yamlcheck.Source(data, "scenario YAML"))
    for i, text in enumerate(overrides or [], 1):
        sources.append(yamlcheck.snippet_source(text, i))
    provenance = yamlcheck.Provenance()
    scenario = Scenario()
    for source in sources:
        try:
            yamlcheck.check(source, Scenario, provenance)
            scenario = yaml_load_typed(schema=Scenario, data=source.text, defaults=scenario)
        except yamlcheck.YamlFieldError as exc:
            raise ConfigError(str(exc), exc.path) from None
        except (RuntimeError, TypeError, ValueError) as exc:  # Drake's loader: anything
            # the walk let through
            raise ConfigError(f"{source.label}: {exc}", "") from None
    try:
        scenario = validate(scenario)
        return checks(scenario) if checks is not None else scenario
    except ConfigError as exc:
        where = provenance.source_of(exc.path) if exc.path else None
        suffix = f" (from {where})" if where else (" (the default value)" if exc.path else "")
        # a rule that ties fields together names the others: say where those came from
        others = []
        for name in dict.fromkeys(re.findall(r"\b[a-z_]+(?:\.[a-z_0-9]+)+\b", str(exc))):
            if name != exc.path and name in provenance:
                others.append(f"{name} from {provenance[name]}")
        if others:
            suffix += f" ({'; '.join(others)})"
        raise ConfigError(f"{exc}{suffix}", exc.path) from None


def dump_scenario(scenario: Scenario) -> str:
    """The scenario as YAML text (every field, so a result says exactly what produced it)."""
    return yaml_dump_typed(scenario)

"""Rotor geometry, the force / moment allocation, and the robot's derived physics.

Rotor ``i`` (i = 0..5) sits at azimuth ``theta_i = i * 60 deg`` on an arm of length
``L``, at ``p_BP_i = L [cos theta_i, sin theta_i, 0]``, and is tilted by
``alpha_i = (-1)^i * tilt`` about its own arm axis.  Its thrust ``gamma_i`` acts along
the rotor axis ``z_P_i = R_BP_i z``; its drag torque ``kappa_i gamma_i`` acts about the
same axis with ``kappa_i = -sign(alpha_i) c_d / c_t``, the spin direction that makes the
drag torque add to the yaw torque the tilt produces (the tilt yaw torque of rotor i is
``-L sin(alpha_i) gamma_i``).

The allocation (body frame B):  ``f_B = G_f gamma``, ``tau_B = G_tau gamma``.

:class:`RobotModel` holds every quantity derived from a :class:`RobotConfig` (allocation,
thrust limits, hover thrusts, rate bounds), computed once; the plant, the actuators and
the controllers all take it from here.
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import PropellerInfo
from scipy.optimize import linprog

from apc_drake.config import GRAVITY, ConfigError, RobotConfig

NUM_ROTORS = 6


def rotor_geometry(robot: RobotConfig):
    """Return (p_BP (6,3), z_BP (6,3) unit rotor axes, kappa (6,) moment ratios, X_BP list)."""
    p, z, kappa, X = [], [], [], []
    for i in range(NUM_ROTORS):
        theta = np.deg2rad(60.0 * i)
        alpha = np.deg2rad(robot.tilt_deg) * (-1) ** i
        arm = np.array([np.cos(theta), np.sin(theta), 0.0])
        R_BP = RotationMatrix.MakeZRotation(theta) @ RotationMatrix.MakeXRotation(alpha)
        p_BP = robot.arm_length * arm
        X.append(RigidTransform(R_BP, p_BP))
        p.append(p_BP)
        z.append(R_BP.matrix()[:, 2])
        kappa.append(-np.sign(alpha) * robot.drag_coefficient / robot.thrust_coefficient
                     if alpha != 0 else (-1) ** i * robot.drag_coefficient / robot.thrust_coefficient)
    return np.array(p), np.array(z), np.array(kappa), X


def allocation_matrices(robot: RobotConfig) -> tuple[np.ndarray, np.ndarray]:
    """G_f, G_tau (3x6): body-frame force and moment per unit thrust of each rotor."""
    model = RobotModel.from_config(robot)
    return model.G_f, model.G_tau


@dc.dataclass(frozen=True)
class RobotModel:
    """The physics of one :class:`RobotConfig`, derived once (see the module docstring)."""

    config: RobotConfig
    mass: float
    J: np.ndarray            # (3,3) inertia about the body origin (= centre of mass), B
    J_inv: np.ndarray
    o_BE: np.ndarray         # (3,) tool tip E in B
    G_f: np.ndarray          # (3,6)
    G_tau: np.ndarray        # (3,6)
    p_BP: np.ndarray         # (6,3) rotor centres in B
    z_BP: np.ndarray         # (6,3) rotor axes in B
    kappa: np.ndarray        # (6,) drag-torque / thrust ratios
    X_BP: tuple              # rotor poses (RigidTransform)
    thrust_min: float        # N, c_t w_min^2
    thrust_max: float        # N, c_t w_max^2
    hover_thrust: np.ndarray  # (6,) N, level hover

    @staticmethod
    def from_config(robot: RobotConfig) -> "RobotModel":
        p, z, kappa, X = rotor_geometry(robot)
        G_f = z.T.copy()
        G_tau = (np.cross(p, z) + kappa[:, None] * z).T
        J = np.diag(np.asarray(robot.inertia, float))
        wrench = np.array([0.0, 0.0, robot.mass * GRAVITY, 0.0, 0.0, 0.0])
        hover = np.linalg.solve(np.vstack([G_f, G_tau]), wrench)
        c = np.ascontiguousarray      # the compiled kernels take C-ordered arrays
        return RobotModel(config=robot, mass=float(robot.mass), J=c(J),
                          J_inv=c(np.linalg.inv(J)), o_BE=c(np.asarray(robot.tool_offset, float)),
                          G_f=c(G_f), G_tau=c(G_tau), p_BP=c(p), z_BP=c(z), kappa=c(kappa),
                          X_BP=tuple(X),
                          thrust_min=robot.thrust_coefficient * robot.rotor_speed_min ** 2,
                          thrust_max=robot.thrust_coefficient * robot.rotor_speed_max ** 2,
                          hover_thrust=hover)

    def thrust_rate_bounds(self, thrust) -> tuple[np.ndarray, np.ndarray]:
        """Thrust-rate bounds (N/s) at the given thrust(s) (N); array in, arrays out.
        Constant (``robot.thrust_rate_limits``) unless ``robot.rotor_acceleration_limits``
        is given; then ``d gamma/dt = 2 sqrt(c_t gamma) dw/dt`` (gamma = c_t w^2)."""
        robot = self.config
        thrust = np.asarray(thrust, dtype=float)
        if robot.rotor_acceleration_limits:
            lo, hi = robot.rotor_acceleration_limits
            w = np.sqrt(np.maximum(thrust, 0.0) * robot.thrust_coefficient)
            return 2.0 * w * lo, 2.0 * w * hi
        lo, hi = robot.thrust_rate_limits
        return np.full(thrust.shape, float(lo)), np.full(thrust.shape, float(hi))

    def check_hover(self) -> None:
        """Raise :class:`ConfigError` if the thrust limits cannot hover the robot."""
        gamma = self.hover_thrust
        if np.any(gamma < self.thrust_min) or np.any(gamma > self.thrust_max):
            raise ConfigError(
                f"robot: the thrust limits [{self.thrust_min:.4g}, {self.thrust_max:.4g}] N "
                f"cannot hover the robot (hover needs {np.round(gamma, 4).tolist()} N); check "
                "robot.mass, robot.rotor_speed_min/max and robot.thrust_coefficient", "robot")


def allocation_condition_number(robot: RobotConfig) -> float:
    """2-norm condition number of the 6x6 allocation [G_f; G_tau]."""
    G_f, G_tau = allocation_matrices(robot)
    return float(np.linalg.cond(np.vstack([G_f, G_tau])))


def propeller_infos(model: RobotModel, body_index, thrust_scale: float = 1.0
                    ) -> list[PropellerInfo]:
    """Drake PropellerInfo list: thrust_ratio 1 so each propeller's command is its thrust
    in N (``thrust_scale`` times it for a plant whose thrust coefficient differs from the
    model's, with the drag moment scaled alike)."""
    return [PropellerInfo(body_index, X_BP=model.X_BP[i], thrust_ratio=float(thrust_scale),
                          moment_ratio=float(model.kappa[i]))
            for i in range(NUM_ROTORS)]


def hover_thrusts(robot: RobotConfig) -> np.ndarray:
    """Thrusts (N) that hover the robot level: [G_f; G_tau] gamma = [0, 0, m g, 0, 0, 0]."""
    return RobotModel.from_config(robot).hover_thrust


def push_capacity(robot: RobotConfig, direction=(1.0, 0.0, 0.0), pitch_deg: float = 0.0) -> float:
    """Largest steady force (N) the tool tip can exert on the environment along ``direction`` (W).

    A linear program over the six thrusts within [thrust_min, thrust_max]: the robot holds
    its attitude (pitch about y_W by ``pitch_deg``, positive nose down) and position while
    pushing with force ``s * direction`` on the environment, which pushes back with
    ``-s * direction`` at the tool tip.  Returns the maximum s.
    """
    model = RobotModel.from_config(robot)
    G_f, G_tau = model.G_f, model.G_tau
    R = RotationMatrix.MakeYRotation(np.deg2rad(pitch_deg)).matrix()
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    o = np.asarray(robot.tool_offset, float)
    # variables [gamma (6), s]; force balance in W: R G_f gamma - m g z - s d = 0
    # moment balance in B: G_tau gamma + o x (R^T (-s d)) = 0
    A_eq = np.zeros((6, 7))
    A_eq[:3, :6] = R @ G_f
    A_eq[:3, 6] = -d
    A_eq[3:, :6] = G_tau
    A_eq[3:, 6] = -np.cross(o, R.T @ d)
    b_eq = np.array([0.0, 0.0, robot.mass * GRAVITY, 0.0, 0.0, 0.0])
    bounds = [(model.thrust_min, model.thrust_max)] * 6 + [(0.0, None)]
    res = linprog(c=np.r_[np.zeros(6), -1.0], A_eq=A_eq, b_eq=b_eq, bounds=bounds,
                  method="highs")
    if not res.success:
        return 0.0
    return float(res.x[6])

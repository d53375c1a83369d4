"""Where a Meshcat camera looks: framed on the robot and, with one, the wall."""

from __future__ import annotations

import numpy as np

from apc_drake.config import Scenario
from apc_drake.hexarotor.tool import initial_tool_position


def camera_pose(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """(camera position, target) in W: the target midway between the robot's body and
    tool tip (and the wall face, when there is a wall), the camera beside it along -y_W,
    a little above, far enough to hold the robot and the wall."""
    sim = scenario.simulation
    body = np.asarray(sim.initial_position, float)
    tip = initial_tool_position(sim.initial_position, sim.initial_yaw_deg,
                                scenario.robot.tool_offset)
    xs = [body[0] - 0.4, tip[0] + 0.1]
    if scenario.wall.enabled:
        xs.append(scenario.wall.face_x + 0.1)
    target = np.array([0.5 * (min(xs) + max(xs)), body[1], body[2]])
    span = max(xs) - min(xs)
    distance = max(2.2, 1.6 * span)
    camera = target + np.array([0.35 * distance, -distance, 0.45 * distance])
    return camera, target


def frame_camera(meshcat, scenario: Scenario) -> None:
    """Point ``meshcat``'s camera at the robot and the wall (:func:`camera_pose`)."""
    camera, target = camera_pose(scenario)
    meshcat.SetCameraPose(camera, target)

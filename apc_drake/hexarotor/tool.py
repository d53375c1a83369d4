"""From the body to the tool tip E: the one place that maps body states to tool states.

The controllers' state (``estimated_state``, 13 numbers) is
``[p_WE (3), v_WE (3), q_WB (4, w first), w_WB_B (3)]``: the tool tip's position and
velocity in W, the body attitude and the body angular velocity in B.  The plant and the
estimator describe the body; these helpers add the tool offset ``o_BE``.
"""

from __future__ import annotations

import math

import numpy as np

from apc_drake.hexarotor.rotation import rotation_matrix_one

ESTIMATED_STATE_SIZE = 13
"""Size of the controllers' state input ``[p_WE, v_WE, q_WB, w_WB_B]``."""


def tool_state(p_WB, v_WB, q_WB, w_WB_B, o_BE) -> np.ndarray:
    """``[p_WE, v_WE, q_WB, w_WB_B]`` (13) from the body pose and twist.

    ``p_WE = p_WB + R o_BE``, ``v_WE = v_WB + (R w_B) x (R o_BE)``; ``q_WB`` is normalized."""
    q = np.asarray(q_WB, float)
    q = q / math.sqrt(float(q @ q))
    R = rotation_matrix_one(q)
    o_W = R @ o_BE
    w_W = R @ w_WB_B
    out = np.empty(ESTIMATED_STATE_SIZE)
    out[0:3] = p_WB
    out[0:3] += o_W
    out[3:6] = v_WB
    out[3] += w_W[1] * o_W[2] - w_W[2] * o_W[1]
    out[4] += w_W[2] * o_W[0] - w_W[0] * o_W[2]
    out[5] += w_W[0] * o_W[1] - w_W[1] * o_W[0]
    out[6:10] = q
    out[10:13] = w_WB_B
    return out


def plant_state_to_tool_state(plant_state, o_BE) -> np.ndarray:
    """The same from a MultibodyPlant free-body state
    ``[q_WB (4), p_WB (3), w_WB_W (3), v_WB_W (3)]``."""
    x = np.asarray(plant_state, float)
    q = x[0:4] / math.sqrt(float(x[0:4] @ x[0:4]))
    w_B = rotation_matrix_one(q).T @ x[7:10]
    return tool_state(x[4:7], x[10:13], q, w_B, o_BE)


def initial_tool_position(initial_position, initial_yaw_deg: float, o_BE) -> np.ndarray:
    """``p_WE`` at a level initial pose with heading ``initial_yaw_deg``."""
    yaw = np.deg2rad(initial_yaw_deg)
    q = np.array([np.cos(yaw / 2.0), 0.0, 0.0, np.sin(yaw / 2.0)])
    return tool_state(initial_position, np.zeros(3), q, np.zeros(3), o_BE)[0:3]

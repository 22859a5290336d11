"""The grasp action [x, y, z, rz, d], written once (DEVELOPERS.md "Cell geometry", docs/NOTES.md §1).

x, y: the point midway between the fingertips (m, robot frame); z: the height of the fingertip bottoms (m);
rz: yaw in degrees, 0 closing along the robot x axis, wrapped to [-90, 90) since the gripper is symmetric;
d: the final fingertip separation (m). The ranges are the paper's.
"""
from __future__ import annotations

import numpy as np

from sculptbot.interfaces.cell import STAGE_CENTER

FIELDS = ("x", "y", "z", "rz", "d")
UNITS = ("m", "m", "m", "deg", "m")
ACTION_LOW = np.array([0.55, -0.035, 0.19, -90.0, 0.005])
ACTION_HIGH = np.array([0.63, 0.035, 0.25, 90.0, 0.05])


def wrap_yaw(rz):
    """Yaw modulo 180, in [-90, 90): a float for a float, an array for an array."""
    return (np.asarray(rz, np.float64) + 90.0) % 180.0 - 90.0 if np.ndim(rz) else (float(rz) + 90.0) % 180.0 - 90.0


def clip_actions(actions) -> np.ndarray:
    """(B, 5) into the ranges; rz first wrapped."""
    a = np.array(actions, np.float64, copy=True).reshape(-1, 5)
    a[:, 3] = wrap_yaw(a[:, 3])
    return np.clip(a, ACTION_LOW, ACTION_HIGH)


def in_range(actions, tol: float = 1e-6) -> np.ndarray:
    """(B,) bool: inside the ranges (the wrap point rz = 90 included: the same yaw as -90)."""
    a = np.asarray(actions, np.float64)
    return np.all((a >= ACTION_LOW - tol) & (a <= ACTION_HIGH + tol), axis=-1)


def out_of_range(action) -> list[str]:
    """What is wrong with one action, field by field ("z=0.3 outside [0.19, 0.25]"); [] when it is fine."""
    a = np.asarray(action, np.float64).reshape(5)
    return [f"{n}={v:g} outside [{lo:g}, {hi:g}]" for n, v, lo, hi in zip(FIELDS, a, ACTION_LOW, ACTION_HIGH)
            if not lo <= v <= hi]


def sample_uniform(rng: np.random.Generator, n: int) -> np.ndarray:
    """n actions uniform in the ranges."""
    return rng.uniform(ACTION_LOW, ACTION_HIGH, size=(n, 5))


# The cell is the same seen from any yaw about the stage centre's vertical axis (a round stage, a start
# cylinder, physics with no preferred direction): turning the state, the target and the actions together
# changes no outcome. The model service uses it to score one problem from several views (ScoreRequest.views).


def turn_points(points, deg: float) -> np.ndarray:
    """(..., 3) points (robot frame) turned by deg about the stage centre's vertical axis (a copy; a whole
    number of turns returns the points exactly as they were)."""
    p = np.array(points, np.float64, copy=True)
    if float(deg) % 360.0 == 0.0:
        return p
    t = np.radians(deg)
    (cx, cy), x, y = STAGE_CENTER, p[..., 0] - STAGE_CENTER[0], p[..., 1] - STAGE_CENTER[1]
    p[..., 0] = cx + np.cos(t) * x - np.sin(t) * y
    p[..., 1] = cy + np.sin(t) * x + np.cos(t) * y
    return p


def turn_actions(actions, deg: float) -> np.ndarray:
    """(B, 5) actions turned with the points: their (x, y) about the axis, their yaw by deg (wrapped). A turned
    action may lie outside the ranges (the box is not round); it is the same grasp relative to the clay."""
    a = np.array(actions, np.float64, copy=True).reshape(-1, 5)
    if float(deg) % 360.0 == 0.0:
        return a
    a[:, :3] = turn_points(a[:, :3], deg)
    a[:, 3] = wrap_yaw(a[:, 3] + deg)
    return a

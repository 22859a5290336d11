"""The small interface an arm backend implements, and the frame conventions every backend shares.

Poses are the fingertip centre: (x, y) midway between the fingertips, z the height of the fingertip bottoms,
with the hand pointing straight down; yaw is the closing axis about z in degrees (0: fingers close along the
robot x axis), wrapped to [-90, 90) because the gripper is symmetric.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation

Progress = Callable[[], None]  # called every state period while a backend call waits on the robot


class RobotError(RuntimeError):
    """The robot failed to do what was asked: a reflex, a motion exception, a lost connection, a timeout."""


from sculptbot.interfaces.action import wrap_yaw as wrap_yaw_deg  # noqa: E402,F401


def yaw_to_quat_xyzw(yaw_deg: float) -> np.ndarray:
    """Hand pointing down (Rx(pi)), rotated about z so the closing axis (the hand's y) lies at `yaw_deg`.

    The hand's y axis after Rx(pi) is -y; Rz(psi) puts it at psi - 90 degrees. Of the two flange yaws that
    give the same (symmetric) grasp we take psi in [-90, 90), nearest franky-sim's and Franka's home yaw 0,
    so joint 7 never turns more than 90 degrees from home and stays inside its limits."""
    yaw = wrap_yaw_deg(yaw_deg)
    psi = yaw + 90.0 if yaw < 0 else yaw - 90.0
    return (Rotation.from_euler("z", math.radians(psi)) * Rotation.from_euler("x", math.pi)).as_quat()


def quat_to_yaw_deg(quat_xyzw) -> float:
    """Yaw of the closing axis (the hand's y axis projected on the table)."""
    y_axis = Rotation.from_quat(np.asarray(quat_xyzw, float)).as_matrix()[:, 1]
    return wrap_yaw_deg(math.degrees(math.atan2(y_axis[1], y_axis[0])))


class ArmBackend(ABC):
    """One robot connection. Methods block until the robot has finished (calling `progress` meanwhile) and
    raise RobotError when it could not.

    A backend has its own `Config` dataclass and is registered under the "sculptbot.arm_backends" entry
    points (pyproject.toml), chosen by the arm service's `backend` key (sculptbot/runtime/backends.py)."""

    @dataclass
    class Config:
        """The backend's own settings (a backend overrides this with its fields)."""

    longest_call_s: float = 10.0  # the longest one call may block (a backend that bounds its calls says so)
    lost_reason: str = ""  # why the last connection was dropped ("" when it was not, or the backend cannot say)

    def __init__(self, config=None):
        self.config = config if config is not None else self.Config()

    @property
    def address(self) -> str:
        """Where the robot is, for messages ("robot at ...")."""
        return ""

    @property
    @abstractmethod
    def connected(self) -> bool: ...

    @abstractmethod
    def connect(self) -> None:
        """Open the connection (raises RobotError when the robot is absent)."""

    @abstractmethod
    def close(self) -> None:
        """Let go of the connection (a backend must not block here: it may be called on a dead one)."""

    def stuck_calls(self) -> list[str]:
        """Calls into the robot's SDK abandoned past their deadline that have still not returned (what each
        was): native state this process cannot free, which may keep it from connecting again."""
        return []

    @abstractmethod
    def move_cartesian(self, position, yaw_deg: float, progress: Progress | None = None) -> None:
        """Move the fingertip centre to `position` with the hand down at `yaw_deg`; return once settled."""

    def move_vertical(self, z: float, progress: Progress | None = None) -> None:
        """Straight up or down to height `z`, x, y and the hand's orientation kept. A backend that can command
        the measured orientation itself should: near yaw 0 the two flange yaws of one grasp swap
        (yaw_to_quat_xyzw), so a yaw measured a hair below 0 commands the flange half a turn round."""
        pos, quat = self.tcp_pose()
        self.move_cartesian([pos[0], pos[1], z], quat_to_yaw_deg(quat), progress)

    @abstractmethod
    def gripper_move(self, width: float, progress: Progress | None = None) -> None:
        """Open or close to `width` (position control: for opening)."""

    @abstractmethod
    def gripper_grasp(self, width: float, progress: Progress | None = None) -> None:
        """Close towards `width` with the configured force (force control: for squeezing)."""

    @abstractmethod
    def gripper_width(self) -> float: ...

    @abstractmethod
    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured fingertip centre position (3,) and hand orientation quaternion (x, y, z, w)."""

    @abstractmethod
    def recover(self) -> bool:
        """Clear robot errors (automatic error recovery); True when the robot is ready again."""

"""The cell's geometry, shared by the world, the cameras, fusion and the planners (DEVELOPERS.md "Cell
geometry"): the stage, the clay's start cylinder, and the four default camera poses. Robot base frame,
metres; camera poses are pose_world_camera 4x4 with the OpenCV camera frame (x right, y down, z forward).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sculptbot.interfaces.world import CameraIntrinsics

__all__ = ["TABLE_Z", "TABLE_XY", "STAGE_CENTER", "STAGE_RADIUS", "STAGE_TOP", "CLAY_RADIUS", "CLAY_HEIGHT",
           "CLAY_CENTER", "FINGER_WIDTH", "FINGER_THICK", "FINGER_HEIGHT", "OPEN_WIDTH", "Camera", "d415_intrinsics", "look_at", "DEFAULT_CAMERA_LAYOUT", "CAMERA_ELEVATION_DEG",
           "default_cameras", "default_camera"]

TABLE_Z = 0.0
LIBFRANKA_PORTS = (1337, 1338)  # the robot's command port, the gripper's: libfranka's, fixed (arm and world)
TABLE_XY = ((-0.3, 1.3), (-0.8, 0.8))  # table top extent, x and y
STAGE_CENTER = np.array([0.6, 0.0])
STAGE_RADIUS = 0.04
STAGE_TOP = 0.2275
CLAY_RADIUS = 0.03
CLAY_HEIGHT = 0.025
CLAY_CENTER = np.array([0.6, 0.0, STAGE_TOP + CLAY_HEIGHT / 2])  # (0.6, 0, 0.24)


# The Franka Hand's fingers as the cell uses them: boxes, fingertip bottoms at the action's z.
FINGER_WIDTH = 0.018  # perpendicular to the closing axis
FINGER_THICK = 0.01  # along the closing axis
FINGER_HEIGHT = 0.06  # from the fingertip bottoms up
OPEN_WIDTH = 0.08  # fingertip separation when open


class Camera(NamedTuple):
    name: str
    intrinsics: CameraIntrinsics
    pose_world_camera: np.ndarray  # 4x4



# ------------------------------------------------------------------------------------------- cameras

def d415_intrinsics(width: int = 640, height: int = 480) -> CameraIntrinsics:
    """A D415 colour stream's pinhole model: about 615 px focal length at 480 rows. The modes (640x480,
    848x480, 1280x720, ...) are scaled and cropped from one sensor, so the focal length follows the height."""
    f = 615.0 * height / 480.0
    return CameraIntrinsics(width=width, height=height, fx=f, fy=f + 0.5 * height / 480.0,
                            cx=(width - 1) / 2.0 + 1.3, cy=(height - 1) / 2.0 - 0.8)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """pose_world_camera of an OpenCV camera at `eye` looking at `target`, image up towards `up`."""
    eye, target, up = (np.asarray(a, float) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
    return pose


# Four cameras on the diagonals around the stage (the arm reaches in along -x), 45 deg down onto the clay.
# Distances differ a little, as they would in a real cell.
DEFAULT_CAMERA_LAYOUT = (  # name, azimuth about the stage (deg, from +x), distance to the clay centre (m)
    ("cam0", 45.0, 0.45),
    ("cam1", 135.0, 0.42),
    ("cam2", 225.0, 0.48),
    ("cam3", 315.0, 0.44),
)
CAMERA_ELEVATION_DEG = 45.0


def default_cameras(width: int = 640, height: int = 480) -> list[Camera]:
    cams = []
    el = np.radians(CAMERA_ELEVATION_DEG)
    for name, az_deg, dist in DEFAULT_CAMERA_LAYOUT:
        az = np.radians(az_deg)
        eye = CLAY_CENTER + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        cams.append(Camera(name, d415_intrinsics(width, height), look_at(eye, CLAY_CENTER)))
    return cams


def default_camera(name: str, width: int = 640, height: int = 480) -> Camera:
    for cam in default_cameras(width, height):
        if cam.name == name:
            return cam
    raise KeyError(f"no default camera {name!r} (have {[c[0] for c in DEFAULT_CAMERA_LAYOUT]})")

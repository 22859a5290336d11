"""Messages between the world, the cameras and the arm. Robot frame, metres, unless a field says otherwise.

A grasp action is [x, y, z, rz, d]: fingertip centre position (m), yaw about z (degrees, wrapped to
[-90, 90)), and final fingertip separation d (m). See docs/NOTES.md §1 for the paper's ranges.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sculptbot.runtime.messages import INT64, Message, array_field, bounded, message, text

__all__ = ["CameraIntrinsics", "CameraFrame", "RenderRequest", "GraspRequest", "GraspResult", "ArmState",
           "PointCloud", "WorldReset", "SnapshotSave", "SnapshotRestore", "CalibrationObjectPlace",
           "CalibrationObjectRemove", "SqueezeRequest", "CALIBRATION_YAW_DEG", "WorldReply",
           "CameraPosesRequest", "CameraPoses", "GroundTruthRequest", "GroundTruth", "ClayState",
           "GraspLog"]


@dataclass
class CameraIntrinsics:
    """Pinhole model of the colour stream (depth is aligned to colour)."""
    width: int = bounded(1, 4096)
    height: int = bounded(1, 4096)
    fx: float = bounded(0.0, 1e6)
    fy: float = bounded(0.0, 1e6)
    cx: float = bounded(-1e6, 1e6)
    cy: float = bounded(-1e6, 1e6)


@message("sculptbot.CameraFrame", 1)
class CameraFrame(Message):
    """One synchronised colour + depth frame. depth_mm is aligned to the colour image; 0 means no depth."""
    camera: str = text(64)
    frame: int = bounded(*INT64)  # per-camera counter
    capture_ns: int = bounded(*INT64)  # when the sensor captured it (camera clock mapped to epoch ns)
    intrinsics: CameraIntrinsics
    color: np.ndarray = array_field(dtype="uint8", shape=(None, None, 3), max_shape=(4096, 4096, 3))
    depth_mm: np.ndarray = array_field(dtype="uint16", shape=(None, None), max_shape=(4096, 4096))
    depth_scale_m: float = bounded(0.0, 1.0, default=0.001)  # metres per depth unit
    serial: str = text(64, default="")


@message("sculptbot.RenderRequest", 1)
class RenderRequest(Message):
    """Ask the simulated world for a camera image. pose_world_camera: 4x4, camera frame is OpenCV
    (x right, y down, z forward). `seed` drives the sensor noise so a render is reproducible."""
    camera: str = text(64)
    intrinsics: CameraIntrinsics
    pose_world_camera: np.ndarray = array_field(dtype="float64", shape=(4, 4))
    seed: int = bounded(0, 2**32 - 1, default=0)
    frame: int = bounded(*INT64, default=0)


@message("sculptbot.GraspRequest", 1)
class GraspRequest(Message):
    action: np.ndarray = array_field(dtype="float64", shape=(5,))  # [x, y, z, rz_deg, d]
    # Names the grasp: a repeat with the same id (a re-sent query, a retry) is answered from what happened
    # the first time and never moves the robot again (services/arm/ledger.py). "" for no such guarantee.
    grasp_id: str = text(128, default="")


@message("sculptbot.GraspResult", 1)
class GraspResult(Message):
    requested: np.ndarray = array_field(dtype="float64", shape=(5,))
    executed: np.ndarray = array_field(dtype="float64", shape=(5,))  # measured: pose at the bottom, width closed
    timings_s: dict | None = None  # phase -> seconds
    ok: bool = True
    error: str = ""
    grasp_id: str = text(128, default="")
    # executed | failed | failed_after_squeeze (ok: a robot error once the fingers had closed; `error` says it) |
    # already_executed (a repeat: nothing moved) | interrupted_before_squeeze |
    # interrupted_during_squeeze | interrupted_after_squeeze (the arm restarted during it: services/arm/ledger.py)
    status: str = "executed"


@message("sculptbot.ArmState", 1)
class ArmState(Message):
    position: np.ndarray = array_field(dtype="float64", shape=(3,))  # fingertip centre (TCP)
    quaternion_xyzw: np.ndarray = array_field(dtype="float64", shape=(4,))
    gripper_width: float = 0.0
    phase: str = "idle"  # idle | above | descend | close | open | retreat | error


@message("sculptbot.PointCloud", 1)
class PointCloud(Message):
    points: np.ndarray = array_field(dtype="float32", shape=(None, 3))
    frame_id: str = "robot"
    colors: np.ndarray | None = array_field(dtype="uint8", shape=(None, 3), default=None)
    source_frames: dict | None = None  # camera -> frame number it was made from
    flags: list[str] | None = None  # e.g. ["missing:cam2"]
    status: str = "ok"


# The simulated world's commands: one request type each, on its own endpoint (interfaces/topics.py), all
# answered with a WorldReply.

# Default yaw of the calibration object when placed: not axis-aligned, so a registration that ignores yaw fails.
CALIBRATION_YAW_DEG = 25.0


@message("sculptbot.WorldReset", 1)
class WorldReset(Message):
    """Put the start cylinder back on the stage (grasp count 0)."""


@message("sculptbot.SnapshotSave", 1)
class SnapshotSave(Message):
    """Keep the clay as it is now under `name` (a later save with the same name overwrites it)."""
    name: str = text(64, default="default")


@message("sculptbot.SnapshotRestore", 1)
class SnapshotRestore(Message):
    """Put back the clay saved under `name`, with the grasp count it had."""
    name: str = text(64, default="default")


@message("sculptbot.CalibrationObjectPlace", 1)
class CalibrationObjectPlace(Message):
    """Stand the calibration object on the stage (the clay is taken off while it stands there)."""
    yaw_deg: float = bounded(-360.0, 360.0, default=CALIBRATION_YAW_DEG)


@message("sculptbot.CalibrationObjectRemove", 1)
class CalibrationObjectRemove(Message):
    """Take the calibration object off the stage; the clay is back."""


@message("sculptbot.SqueezeRequest", 1)
class SqueezeRequest(Message):
    """Squeeze the clay with an action [x, y, z, rz_deg, d] without the arm (a world with simulate_robot
    false, data collection)."""
    action: np.ndarray = array_field(dtype="float64", shape=(5,))


@message("sculptbot.CameraPosesRequest", 1)
class CameraPosesRequest(Message):
    """Ask fusion for the camera calibration it fuses with (fusion/calibration)."""


@message("sculptbot.CameraPoses", 1)
class CameraPoses(Message):
    """Each camera's pose in the robot frame (pose_robot_camera, 4x4; camera frame OpenCV: x right, y down,
    z forward), as fusion uses them; `source` names the calibration file."""
    poses: np.ndarray = array_field(dtype="float64", shape=(None, 4, 4), max_shape=(64, 4, 4))
    cameras: list[str] | None = None  # one name per pose
    source: str = text(1024, default="")


@message("sculptbot.WorldReply", 1)
class WorldReply(Message):
    ok: bool
    detail: str = ""
    grasps: int = 0  # grasps applied since the last reset


@message("sculptbot.GroundTruthRequest", 1)
class GroundTruthRequest(Message):
    surface_points: int = bounded(1, 1_000_000, default=4096)
    seed: int = bounded(0, 2**32 - 1, default=0)


@message("sculptbot.GroundTruth", 1)
class GroundTruth(Message):
    particles: np.ndarray = array_field(dtype="float32", shape=(None, 3))
    surface: np.ndarray = array_field(dtype="float32", shape=(None, 3))
    grasps: int = 0


@message("sculptbot.ClayState", 1)
class ClayState(Message):
    """The simulated world's live state, retained (on "world/state") after every change so that a restarted
    world carries on where it was: the full MPM state of the clay (services/world/clay.py ClaySim.get_state,
    simulation frame), the grasps since the last reset, and the calibration object's yaw if it stands on the
    stage (NaN when not)."""
    fidelity: str
    x: np.ndarray = array_field(dtype="float32", shape=(None, 3))
    v: np.ndarray = array_field(dtype="float32", shape=(None, 3))
    C: np.ndarray = array_field(dtype="float32", shape=(None, 3, 3))
    b: np.ndarray = array_field(dtype="float32", shape=(None, 3, 3))
    sim_grasps: int = 0
    grasps: int = 0
    calibration_yaw_deg: float = float("nan")


@message("sculptbot.GraspLog", 1)
class GraspLog(Message):
    """The arm's retained state: recent grasp ids -> {status: running | done | failed | interrupted, phase,
    requested, executed, error} (services/arm/ledger.py)."""
    entries: dict | None = None

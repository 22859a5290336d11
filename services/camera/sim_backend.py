"""A simulated camera: every read asks the world to render it ("world/render")."""
from __future__ import annotations

import dataclasses
import math
import zlib
from dataclasses import dataclass

import numpy as np

from sculptbot.runtime.bus import QueryError
from sculptbot.interfaces import CameraFrame, CameraIntrinsics, RenderRequest, cell
from services.camera.backend import CameraBackend, Query, Stream
from sculptbot.interfaces.topics import WORLD_RENDER

RENDER_TOPIC = WORLD_RENDER.topic


def frame_seed(base: int, camera: str, frame: int) -> int:
    """Noise seed of one frame: a function of (base, camera, frame) only, the same in every process (crc32,
    not Python's salted hash), so a capture round renders identically when replayed."""
    state = np.random.SeedSequence([base & 0xFFFFFFFF, zlib.crc32(camera.encode()), frame & 0xFFFFFFFF])
    return int(state.generate_state(1, np.uint32)[0])


class NoDefaultCamera(ValueError, KeyError):
    """A sim camera named for no camera of the cell, with no pose of its own: a ValueError, as every refused
    config value is (`up --dry-run` reports those), and a KeyError, as cell.default_camera's lookup raised."""

    def __str__(self) -> str:   # KeyError's would quote the message
        return str(self.args[0]) if self.args else ""


class SimCamera(CameraBackend):
    """Each read asks the world to render this camera: the default camera of its name (sculptbot/interfaces/
    cell.py) unless the config gives a pose or intrinsics."""

    @dataclass
    class Config:
        pose_world_camera: list | None = None  # 4x4 (nested list); default: the cell's camera of this name
        intrinsics: dict | None = None  # {fx, fy, cx, cy}; default: D415-like for width x height
        seed: int = 0  # base of the per-frame noise seeds

        def __post_init__(self):   # here, not at start: `up --dry-run` builds Configs, never backends
            if self.pose_world_camera is not None:
                problem = pose_problem(self.pose_world_camera)
                if problem:
                    raise ValueError(f"pose_world_camera must be a camera's 4x4 rigid pose in the world frame "
                                     f"(metres): {problem}")
            if self.intrinsics is not None:
                intrinsics_problem(self.intrinsics)
            if not 0 <= self.seed <= 2**32 - 1:   # a RenderRequest's seed is 32 bits (sculptbot/interfaces/world.py)
                raise ValueError(f"seed must be in 0..{2**32 - 1}, got {self.seed}")

        def check_stream(self, name: str, width: int, height: int, fps: float) -> None:
            """The camera service's settings against this backend's (CameraService.Config): a camera with no
            pose_world_camera takes the cell's default camera of its name, so that name must be one.
            name "": the service's name decides (checked again when the service is built with it)."""
            known = [n for n, _, _ in cell.DEFAULT_CAMERA_LAYOUT]
            if name and self.pose_world_camera is None and name not in known:
                raise NoDefaultCamera(f"name {name!r}: the sim camera has no default pose for it (the cell's cameras: "
                                 f"{', '.join(known)}, sculptbot/interfaces/cell.py); give pose_world_camera "
                                 f"(and intrinsics) for another camera")

    def __init__(self, stream: Stream, config: "SimCamera.Config", query: Query | None = None):
        super().__init__(stream, config, query)
        if query is None:
            raise ValueError("the sim camera renders through world/render: it needs the service's query")
        self.name, self.seed, self.timeout_s = stream.name, config.seed, stream.timeout_s
        self.intrinsics, self.pose = sim_geometry(stream, config)
        self.serial = f"sim-{stream.name}"

    def open(self) -> None:  # nothing to start: the world renders on request
        self.last_error = ""

    def read(self, frame: int, now_ns: int) -> CameraFrame | None:
        request = RenderRequest(camera=self.name, intrinsics=self.intrinsics, pose_world_camera=self.pose,
                                seed=frame_seed(self.seed, self.name, frame), frame=frame)
        try:
            reply = self._query(RENDER_TOPIC, request, CameraFrame, self.timeout_s)
        except QueryError as exc:
            self.last_error = f"world did not render: {exc}"
            return None
        K = self.intrinsics
        if reply.color.shape != (K.height, K.width, 3) or reply.depth_mm.shape != (K.height, K.width):
            self.last_error = (f"world rendered {reply.color.shape} / {reply.depth_mm.shape}, "
                               f"asked for {K.height}x{K.width}")
            return None
        self.last_error = ""
        # The round's trigger time is the capture time: every camera of a round shares it.
        return dataclasses.replace(reply, camera=self.name, frame=frame, capture_ns=now_ns, serial=self.serial)

    def close(self) -> None:
        pass


def sim_geometry(stream: Stream, config: SimCamera.Config) -> tuple[CameraIntrinsics, np.ndarray]:
    """The sim camera's intrinsics and pose: from the config, else the cell's default camera of that name."""
    if config.intrinsics:
        intrinsics = CameraIntrinsics(width=stream.width, height=stream.height, **config.intrinsics)
    else:
        intrinsics = cell.d415_intrinsics(stream.width, stream.height)
    if config.pose_world_camera is not None:
        pose = np.asarray(config.pose_world_camera, float).reshape(4, 4)
    else:
        pose = cell.default_camera(stream.name, stream.width, stream.height).pose_world_camera
    return intrinsics, pose


# A pose typed by hand to 4 decimals passes; a scaled, sheared or mirrored matrix does not.
RIGID_TOLERANCE = 1e-3
INTRINSICS_KEYS = ("fx", "fy", "cx", "cy")   # width and height are the camera service's


def pose_problem(value) -> str | None:
    """Why `value` is not a 4x4 rigid transform of finite numbers (rotation orthonormal, det +1, last row
    [0, 0, 0, 1]), or None."""
    if (not isinstance(value, (list, tuple)) or len(value) != 4
            or not all(isinstance(r, (list, tuple)) and len(r) == 4 for r in value)
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for r in value for v in r)):
        return f"it must be 4 rows of 4 numbers, got {value!r}"
    T = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(T)):
        return f"it holds NaN or infinity: {T.tolist()}"
    if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-6:
        return f"its last row must be [0, 0, 0, 1], got {T[3].tolist()}"
    R = T[:3, :3]
    error, det = float(np.abs(R.T @ R - np.eye(3)).max()), float(np.linalg.det(R))
    if error > RIGID_TOLERANCE or abs(det - 1.0) > RIGID_TOLERANCE:
        return (f"its rotation is not orthonormal with determinant +1 (to {RIGID_TOLERANCE:g}): R^T R is off "
                f"the identity by {error:.3g}, det {det:.6g}")
    return None


def intrinsics_problem(value) -> None:
    """ValueError unless `value` is {fx, fy, cx, cy}: focal lengths in (0, 1e6] px, the principal point
    finite, within CameraIntrinsics' limits (sculptbot/interfaces/world.py)."""
    if not isinstance(value, dict) or sorted(value) != sorted(INTRINSICS_KEYS):
        keys = sorted(value) if isinstance(value, dict) else type(value).__name__
        raise ValueError(f"intrinsics must be a mapping of exactly {', '.join(INTRINSICS_KEYS)} (pixels; width "
                         f"and height are the camera's), got {keys}")
    for key in INTRINSICS_KEYS:
        v = value[key]
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            raise ValueError(f"intrinsics {key} must be a finite number, got {v!r}")
    for key in ("fx", "fy"):
        if not 0 < value[key] <= 1e6:
            raise ValueError(f"intrinsics {key} must be in (0, 1e6] pixels, got {value[key]}")
    for key in ("cx", "cy"):
        if not -1e6 <= value[key] <= 1e6:
            raise ValueError(f"intrinsics {key} must be in [-1e6, 1e6] pixels, got {value[key]}")

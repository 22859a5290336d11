"""A simulated camera: every read asks the world to render it ("world/render")."""
from __future__ import annotations

import dataclasses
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


class SimCamera(CameraBackend):
    """Each read asks the world to render this camera: the default camera of its name (sculptbot/interfaces/
    cell.py) unless the config gives a pose or intrinsics."""

    @dataclass
    class Config:
        pose_world_camera: list | None = None  # 4x4 (nested list); default: the cell's camera of this name
        intrinsics: dict | None = None  # {fx, fy, cx, cy}; default: D415-like for width x height
        seed: int = 0  # base of the per-frame noise seeds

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

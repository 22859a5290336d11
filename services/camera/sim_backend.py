"""A simulated camera: every read asks the world to render it ("world/render")."""
from __future__ import annotations

import dataclasses
import zlib
from typing import Callable

import numpy as np

from sculptbot.runtime.bus import QueryError
from sculptbot.interfaces import CameraFrame, CameraIntrinsics, RenderRequest
from services.camera.backend import CameraBackend
from sculptbot.interfaces.topics import WORLD_RENDER

RENDER_TOPIC = WORLD_RENDER.topic


def frame_seed(base: int, camera: str, frame: int) -> int:
    """Noise seed of one frame: a function of (base, camera, frame) only, the same in every process (crc32,
    not Python's salted hash), so a capture round renders identically when replayed."""
    state = np.random.SeedSequence([base & 0xFFFFFFFF, zlib.crc32(camera.encode()), frame & 0xFFFFFFFF])
    return int(state.generate_state(1, np.uint32)[0])


class SimBackend(CameraBackend):
    def __init__(self, name: str, intrinsics: CameraIntrinsics, pose_world_camera: np.ndarray,
                 query: Callable, seed: int = 0, timeout_s: float = 5.0):
        self.name, self.intrinsics, self.seed, self.timeout_s = name, intrinsics, seed, timeout_s
        self.pose = np.asarray(pose_world_camera, float).reshape(4, 4)
        self._query = query
        self.serial = f"sim-{name}"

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

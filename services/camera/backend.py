"""The one interface every camera implementation provides, and the stream settings every one is given.

A backend is a class with its own `Config` dataclass, registered under the "sculptbot.camera_backends"
entry points (pyproject.toml) and chosen by the camera service's `backend` key
(sculptbot/runtime/backends.py). The installed ones: sim_backend.py (renders from the simulated world) and
realsense_backend.py (a RealSense device or a recording of one).
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable

from sculptbot.interfaces import CameraFrame, CameraIntrinsics

# ctx.query of the camera service (sculptbot/runtime/service.py Context): for backends that ask another
# service for their frames, as the sim camera asks the world.
Query = Callable


@dataclass(frozen=True)
class Stream:
    """What the camera service asks of any backend."""
    name: str  # the camera's name (topics camera/{name}/...)
    width: int
    height: int
    fps: float  # the device's stream rate (and the service's rate when free-running)
    trigger: bool  # frames are taken on request (a capture round), not streamed freely
    timeout_s: float  # longest wait for one frame


class CameraBackend(ABC):
    """open() once, then read() per capture, close() at the end.

    read() returns a CameraFrame (colour RGB uint8, depth uint16 mm aligned to colour) or None when no frame
    came (timeout, device gone, world not answering); the reason is then in `last_error`. Backends never
    raise from read(): a camera that stops delivering is a health state, not a crash (the camera service
    catches what one raises anyway, as a lost frame). open() checks what it can (streams, formats) and
    raises with a message naming the device or file, so a camera that opens delivers frames.

    `reopen_on_failure`: the camera service closes and reopens the backend after repeated failed reads (a
    device that stopped delivering); `ended`: no frame will ever come (a recording played to its end), so
    it is not reopened."""

    @dataclass
    class Config:
        """The backend's own settings (a backend overrides this with its fields)."""

    intrinsics: CameraIntrinsics | None = None  # of the colour stream, known after open()
    serial: str = ""
    last_error: str = ""
    reopen_on_failure: bool = False
    ended: bool = False

    def __init__(self, stream: Stream, config, query: Query | None = None):
        self.stream, self.config, self._query = stream, config, query

    @abstractmethod
    def open(self) -> None:
        """Start streaming; raises (with a clear message) when the camera cannot be opened."""

    @abstractmethod
    def read(self, frame: int, now_ns: int) -> CameraFrame | None:
        """The next synchronised frame, numbered `frame`; `now_ns` is the capture request's event time."""

    @abstractmethod
    def close(self) -> None:
        """Stop streaming; safe to call twice or after a failed open()."""

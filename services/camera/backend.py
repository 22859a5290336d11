"""The one interface every camera implementation provides."""
from __future__ import annotations

from abc import ABC, abstractmethod

from sculptbot.interfaces import CameraFrame, CameraIntrinsics


class CameraBackend(ABC):
    """open() once, then read() per capture, close() at the end.

    read() returns a CameraFrame (colour RGB uint8, depth uint16 mm aligned to colour) or None when no frame
    came (timeout, device gone, world not answering); the reason is then in `last_error`. Backends never
    raise from read(): a camera that stops delivering is a health state, not a crash."""

    intrinsics: CameraIntrinsics | None = None  # of the colour stream, known after open()
    serial: str = ""
    last_error: str = ""

    @abstractmethod
    def open(self) -> None:
        """Start streaming; raises (with a clear message) when the camera cannot be opened."""

    @abstractmethod
    def read(self, frame: int, now_ns: int) -> CameraFrame | None:
        """The next synchronised frame, numbered `frame`; `now_ns` is the capture request's event time."""

    @abstractmethod
    def close(self) -> None:
        """Stop streaming; safe to call twice or after a failed open()."""

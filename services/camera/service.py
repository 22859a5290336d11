"""The camera service: one process per camera, publishing CameraFrame on f"camera/{name}/frames".

With `compression` ("DEPTH+COLOUR" codecs, e.g. "zstd+jpeg"; sculptbot/interfaces/frames.py) it publishes
CompressedCameraFrame on f"camera/{name}/compressed" instead, for a link between machines; fusion reads either.

Two capture modes:
- trigger=True: one frame per Tick on "camera/trigger", numbered with the tick's count (the capture round),
  so the four cameras of the simulated cell capture synchronous rounds; with the sim backend the outputs
  follow from the triggers and the world's replies alone (replayable);
- trigger=False: free-running at `fps`, frames numbered 0, 1, 2, ...

A camera that stops delivering (no frames, world not answering, device unplugged or never opened) keeps
serving and says so in its heartbeat: health() -> ("degraded", {"camera": "no frames for X s", ...}).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from sculptbot.interfaces import Tick
from sculptbot.interfaces.frames import COLOR_CODECS, DEPTH_CODECS, compress_frame
from sculptbot.interfaces.topics import CAMERA_TRIGGER, camera_compressed, camera_frames
from sculptbot.runtime.backends import BackendService
from sculptbot.runtime.service import Input, Output
from services.camera.backend import CameraBackend, Stream

TRIGGER_TOPIC = CAMERA_TRIGGER.topic


class CameraService(BackendService):
    """One camera; its device is a backend (services/camera/backend.py), chosen by `backend`, with the
    backend's own settings beside the service's in one flat config (sculptbot/runtime/backends.py)."""
    kind = "camera"
    backend_group = "sculptbot.camera_backends"

    @dataclass
    class Config:
        name: str = ""  # the camera: topics camera/{name}/...; empty: the service's name, else cam0
        backend: str = "sim"  # an entry point of "sculptbot.camera_backends": sim | realsense
        width: int = 640
        height: int = 480
        fps: float = 30.0  # free-running rate (and the device's stream rate)
        trigger: bool = False  # capture on "camera/trigger" ticks instead of free-running
        timeout_s: float = 5.0  # longest wait for one frame (sim: for the world's render)
        stale_after_s: float = 2.0  # free-running: degraded after this long without a frame
        reopen_s: float = 2.0  # retry opening a camera that failed to open this often
        compression: str = ""  # "" raw frames; "DEPTH+COLOUR": depth zstd|png, colour zstd|jpeg (frames.py)
        jpeg_quality: int = 90
        backend_config: object = None  # the backend's own Config (SimCamera.Config, ...); None: its defaults

    def __init__(self, config=None, name=None):
        config = config if config is not None else self.Config()
        if not config.name:
            config = dataclasses.replace(config, name=name or "cam0")
        super().__init__(config, name or config.name)
        c = self.config
        self.codecs = parse_compression(c.compression, c.jpeg_quality)
        self.outputs = ({"frames": Output(camera_frames(c.name))} if self.codecs is None
                        else {"compressed": Output(camera_compressed(c.name))})
        if c.trigger:
            self.inputs = {"trigger": Input(CAMERA_TRIGGER, handler=self.on_trigger)}
        else:
            self.tick_period_s = 1.0 / c.fps
        self.backend: CameraBackend | None = None
        self.opened = False
        self.open_error = ""
        self.next_frame = 0
        self.frames = self.misses = 0
        self.start_ns = self.last_ok_ns = self.last_try_ns = self.last_open_try_ns = 0
        self.last_failed = False
        self.last_reason = ""

    def stream(self) -> Stream:
        c = self.config
        return Stream(name=c.name, width=c.width, height=c.height, fps=c.fps, trigger=c.trigger,
                      timeout_s=c.timeout_s)

    def _try_open(self, now_ns: int) -> bool:
        self.last_open_try_ns = now_ns
        try:
            self.backend.open()
        except Exception as exc:  # no device, bad file, SDK missing: reported, retried, never fatal
            self.open_error = f"{type(exc).__name__}: {exc}"
            self.log.warning("camera %s did not open: %s", self.config.name, self.open_error)
            return False
        self.opened, self.open_error = True, ""
        return True

    # ------------------------------------------------------------------------------------- handlers
    def start(self, ctx) -> None:
        self.start_ns = ctx.now_ns
        self.backend = self.backend_class(self.stream(), self.config.backend_config, ctx.query)
        self._try_open(ctx.now_ns)

    def on_trigger(self, ctx, msg: Tick) -> None:
        self.capture(ctx, int(msg.count))

    def on_tick(self, ctx) -> None:
        if self.capture(ctx, self.next_frame):
            self.next_frame += 1

    def capture(self, ctx, frame: int) -> bool:
        now = ctx.now_ns
        self.last_try_ns = now
        if not self.opened:
            if now - self.last_open_try_ns < self.config.reopen_s * 1e9 or not self._try_open(now):
                self._missed("camera not open: " + self.open_error)
                return False
        result = self.backend.read(frame, now)
        if result is None:
            self._missed(self.backend.last_error or "no frame")
            return False
        if self.codecs is None:
            ctx.publish("frames", result)
        else:
            ctx.publish("compressed", compress_frame(result, *self.codecs, quality=self.config.jpeg_quality))
        self.frames += 1
        self.last_ok_ns, self.last_failed = now, False
        return True

    def _missed(self, why: str) -> None:
        self.misses += 1
        if not self.last_failed:
            self.log.warning("camera %s: %s", self.config.name, why)
        self.last_failed, self.last_reason = True, why

    def stop(self, ctx) -> None:
        if self.backend is not None:
            self.backend.close()

    def health(self) -> tuple[str, dict]:
        details = {"frames": self.frames, "missed": self.misses, "backend": self.config.backend}
        if not self.opened:
            details["camera"] = f"not open: {self.open_error}"
            return "degraded", details
        since = (self.last_try_ns - (self.last_ok_ns or self.start_ns)) / 1e9
        # A trigger that found no frame is a lost round; free-running, a dropped frame is only noise.
        if self.last_failed and (self.config.trigger or since >= self.config.stale_after_s):
            details["camera"] = f"no frames for {since:.1f} s"
            details["error"] = self.last_reason
            return "degraded", details
        return "running", details



def parse_compression(text: str, quality: int) -> tuple[str, str] | None:
    """"zstd+jpeg" -> ("zstd", "jpeg"); "" -> None (raw frames). A bad value is a config error, named."""
    if not text:
        return None
    depth, _, color = text.partition("+")
    if depth not in DEPTH_CODECS or color not in COLOR_CODECS:
        raise ValueError(f"camera compression {text!r}: expected DEPTH+COLOUR with DEPTH one of {DEPTH_CODECS} "
                         f"and COLOUR one of {COLOR_CODECS}, e.g. 'zstd+jpeg'")
    if color == "jpeg" and not 1 <= quality <= 95:
        raise ValueError(f"camera jpeg_quality must be in 1..95, got {quality}")
    return depth, color

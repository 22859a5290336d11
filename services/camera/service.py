"""The camera service: one process per camera, publishing CameraFrame on f"camera/{name}/frames".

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

import numpy as np

from sculptbot.interfaces import CameraIntrinsics
from sculptbot.runtime.service import Input, Output, Service
from services.camera.backend import CameraBackend
from sculptbot.interfaces.topics import CAMERA_TRIGGER, camera_frames

TRIGGER_TOPIC = CAMERA_TRIGGER.topic
BACKENDS = ("sim", "realsense")


class CameraService(Service):
    kind = "camera"

    @dataclass
    class Config:
        name: str = ""  # the camera: topics camera/{name}/...; empty: the service's name, else cam0
        backend: str = "sim"  # sim | realsense
        serial: str = ""  # realsense: which device (empty: the only one)
        width: int = 640
        height: int = 480
        fps: float = 30.0  # free-running rate (and the realsense stream rate)
        trigger: bool = False  # capture on "camera/trigger" ticks instead of free-running
        file: str = ""  # realsense: play this recording (.db3/.bag) instead of a device
        realtime: bool = True  # realsense recording: play at recorded speed (False: every frame, no drops)
        pose_world_camera: list | None = None  # sim: 4x4 (nested list); default scene.default_cameras()[name]
        intrinsics: dict | None = None  # sim: {fx, fy, cx, cy}; default D415-like for width x height
        seed: int = 0  # sim: base of the per-frame noise seeds
        timeout_s: float = 5.0  # longest wait for one frame (sim: for the world's render)
        stale_after_s: float = 2.0  # free-running: degraded after this long without a frame
        reopen_s: float = 2.0  # retry opening a camera that failed to open this often

    def __init__(self, config=None, name=None):
        config = config if config is not None else self.Config()
        if not config.name:
            config = dataclasses.replace(config, name=name or "cam0")
        super().__init__(config, name or config.name)
        c = self.config
        if c.backend not in BACKENDS:
            raise ValueError(f"camera backend {c.backend!r} unknown (one of {BACKENDS})")
        self.outputs = {"frames": Output(camera_frames(c.name))}
        if c.trigger:
            self.inputs = {"trigger": Input(CAMERA_TRIGGER)}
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

    # ------------------------------------------------------------------------------------- backends
    def make_backend(self, ctx) -> CameraBackend:
        c = self.config
        if c.backend == "sim":
            from services.camera.sim_backend import SimBackend
            intrinsics, pose = sim_geometry(c)
            return SimBackend(c.name, intrinsics, pose, ctx.query, seed=c.seed, timeout_s=c.timeout_s)
        from services.camera.realsense_backend import RealSenseBackend
        return RealSenseBackend(name=c.name, serial=c.serial, width=c.width, height=c.height, fps=c.fps,
                                file=c.file, realtime=c.realtime, timeout_s=c.timeout_s,
                                freshest=c.trigger and not c.file)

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
        self.backend = self.make_backend(ctx)
        self._try_open(ctx.now_ns)

    def on_message(self, ctx, name, msg) -> None:
        if name == "trigger":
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
        ctx.publish("frames", result)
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


def sim_geometry(c: CameraService.Config) -> tuple[CameraIntrinsics, np.ndarray]:
    """The sim camera's intrinsics and pose: from the config, else the default camera of that name."""
    from sculptbot.interfaces import cell as scene
    if c.intrinsics:
        intrinsics = CameraIntrinsics(width=c.width, height=c.height, **c.intrinsics)
    else:
        intrinsics = scene.d415_intrinsics(c.width, c.height)
    if c.pose_world_camera is not None:
        pose = np.asarray(c.pose_world_camera, float).reshape(4, 4)
    else:
        pose = scene.default_camera(c.name, c.width, c.height).pose_world_camera
    return intrinsics, pose
